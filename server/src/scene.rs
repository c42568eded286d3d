//! What the operator asks of each stream's picture, and the settings the controller turns.
//!
//! [`SceneRequest`] is a renderer scene preset with overrides (transfer function and its light
//! extinction, lights, camera, viewport) plus the constraints the controller must meet (method,
//! latency budget, minimum accuracy); [`SceneUpdate`] changes part of it. [`SceneRequest::resolve`] turns a request and
//! the controller's [`Settings`] into the renderer's [`Scene`]: every range a scene has is the
//! renderer's ([`Scene::validate`]); only the stream's own knobs (latency budget, accuracy bound)
//! are checked here. [`Scenes`] holds the request of every stream.
//!
//! Methods are the renderer's [`Method`]. The JSON API, `/metrics` and the config file spell them
//! in snake_case (`pi_ics`, [`Method::snake_name`]) as they always have; every reader accepts the
//! renderer's kebab-case too.

use std::collections::BTreeMap;
use std::sync::Mutex;

use renderer::scene::snake_case_method;
use renderer::{Light, Method, Scene, TransferFunction, Viewport};

/// The quality knobs of one frame: what the controller decides (the renderer's).
pub use renderer::Settings;
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// Longest accepted latency budget: beyond ten seconds a "live" view is not live.
pub const MAX_LATENCY_BUDGET_S: f64 = 10.0;

/// Largest accepted minimum-accuracy bound ([`renderer::metrics::ERROR_METRIC`], 8-bit sRGB
/// scaled to [0, 1]).
pub const MAX_ERROR_MAD_COVERED: f64 = 1.0;

/// Whether the controller may pick the method or the user fixed it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case", tag = "mode", content = "method")]
pub enum MethodChoice {
    /// The controller picks among every method on the frontier.
    #[default]
    Auto,
    /// Only points of this method are candidates; the controller still picks `d` and `n`.
    Fixed(#[serde(with = "snake_case_method")] Method),
}

/// What the operator asks of one stream. Every field has a sensible default so a stream that
/// nobody configured renders the beating heart preset; `None` fields take the preset's value.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SceneRequest {
    /// Name of a renderer scene preset (`renderer::Scene::builtin`): TF, camera and light.
    pub preset: String,
    /// Transfer-function preset name (`renderer::TransferFunction::preset`) replacing the
    /// scene preset's.
    pub transfer_function: Option<String>,
    pub method: MethodChoice,
    /// Chromatic extinction: the light's extinction per channel relative to the opacity's, given
    /// to every control point of the TF (`renderer::ControlPoint::extinction`); `None` keeps the
    /// TF's own.
    pub extinction: Option<[f32; 3]>,
    /// The lights (`renderer::Light`, at most `renderer::scene::MAX_LIGHTS`, each field
    /// optional), replacing the preset's; `None` keeps the preset's, `[]` is ambient only.
    /// Directions are normalised on update.
    pub lights: Option<Vec<Light>>,
    /// Light direction in view space (towards the light) of the first light; normalised on update.
    pub light_dir: Option<[f32; 3]>,
    /// Camera orbit around the volume centre, degrees; the azimuth is kept in [0, 360).
    pub camera_azimuth_deg: Option<f32>,
    pub camera_elevation_deg: Option<f32>,
    /// Output image size in pixels.
    pub viewport: [u32; 2],
    /// The longest acceptable time from arrival to frame ready; the deadline is
    /// `min(inter-arrival period, latency_budget_s)`.
    pub latency_budget_s: f64,
    /// Minimum accuracy as the largest acceptable error ([`renderer::metrics::ERROR_METRIC`]:
    /// mean absolute difference over covered pixels to the converged reference) — the
    /// frontier's, corrected by the stream's audits; `None` accepts every point. This bounds `d`
    /// from above.
    pub max_error_mad_covered: Option<f64>,
}

impl Default for SceneRequest {
    fn default() -> Self {
        SceneRequest {
            preset: "heart".to_owned(),
            transfer_function: None,
            method: MethodChoice::Auto,
            extinction: None,
            lights: None,
            light_dir: None,
            camera_azimuth_deg: None,
            camera_elevation_deg: None,
            viewport: [256, 256],
            latency_budget_s: 0.1,
            max_error_mad_covered: None,
        }
    }
}

/// Why a scene request or update was refused. The running scene is left unchanged on every
/// error.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum SceneUpdateError {
    #[error("unknown scene preset {0:?}; known: {known}", known = Scene::BUILTINS.join(", "))]
    UnknownPreset(String),
    #[error(
        "unknown transfer-function preset {0:?}; known: {known}",
        known = TransferFunction::PRESETS.join(", ")
    )]
    UnknownTransferFunction(String),
    /// The renderer refused the scene; `field` is the request's field it came from.
    #[error("{field}: {source}")]
    Scene {
        field: &'static str,
        source: renderer::SceneError,
    },
    #[error("latency budget {0} s must be in (0, {MAX_LATENCY_BUDGET_S}]")]
    LatencyBudget(f64),
    #[error("max_error_mad_covered {0} must be in (0, {MAX_ERROR_MAD_COVERED}] or null")]
    MaxError(f64),
    #[error("unknown stream {0:?}")]
    UnknownStream(String),
}

impl SceneUpdateError {
    /// Names the request field a renderer scene error comes from (`request` is the request
    /// that made the scene: the first light's direction is `light_dir` where that set it).
    fn from_scene(source: renderer::SceneError, request: &SceneRequest) -> Self {
        let path = match &source {
            renderer::SceneError::Invalid { field, .. } => field.as_str(),
            _ => "",
        };
        let field = if path.starts_with("lights[0].direction") && request.light_dir.is_some() {
            "light_dir"
        } else if path.contains(".extinction") && request.extinction.is_some() {
            "extinction"
        } else {
            [
                ("camera.azimuth_deg", "camera_azimuth_deg"),
                ("camera.elevation_deg", "camera_elevation_deg"),
                ("lights", "lights"),
                ("viewport.", "viewport"),
                ("transfer_function", "transfer_function"),
                ("method", "method"),
                ("slice_distance", "slice_distance"),
                ("subsamples", "subsamples"),
            ]
            .into_iter()
            .find(|(prefix, _)| path.starts_with(prefix))
            .map_or("preset", |(_, f)| f)
        };
        SceneUpdateError::Scene { field, source }
    }
}

/// A partial scene change: every `Some` field replaces the current value.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SceneUpdate {
    pub preset: Option<String>,
    pub transfer_function: Option<String>,
    pub method: Option<MethodChoice>,
    /// `Some(None)` (JSON `null`) goes back to the TF's own extinction.
    #[serde(default, with = "double_option")]
    pub extinction: Option<Option<[f32; 3]>>,
    /// Replaces every light (and the direction `light_dir` gave, unless the update sets that
    /// too); `Some(None)` (JSON `null`) goes back to the preset's lights.
    #[serde(default, with = "double_option")]
    pub lights: Option<Option<Vec<Light>>>,
    pub light_dir: Option<[f32; 3]>,
    pub camera_azimuth_deg: Option<f32>,
    pub camera_elevation_deg: Option<f32>,
    pub viewport: Option<[u32; 2]>,
    pub latency_budget_s: Option<f64>,
    /// `Some(None)` clears the bound (JSON `null`), `Some(Some(x))` sets it.
    #[serde(default, with = "double_option")]
    pub max_error_mad_covered: Option<Option<f64>>,
}

/// A field that may be absent (unchanged), `null` (cleared) or a value.
mod double_option {
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    pub fn serialize<S: Serializer, T: Serialize>(
        v: &Option<Option<T>>,
        s: S,
    ) -> Result<S::Ok, S::Error> {
        match v {
            None => s.serialize_none(),
            Some(inner) => inner.serialize(s),
        }
    }

    pub fn deserialize<'de, D: Deserializer<'de>, T: Deserialize<'de>>(
        d: D,
    ) -> Result<Option<Option<T>>, D::Error> {
        Option::<T>::deserialize(d).map(Some)
    }
}

impl SceneRequest {
    /// The preset with this request's overrides; the method, `d` and `n` are the preset's.
    fn preset_scene(&self) -> Result<Scene, SceneUpdateError> {
        let mut scene = Scene::builtin(&self.preset)
            .ok_or_else(|| SceneUpdateError::UnknownPreset(self.preset.clone()))?;
        if let Some(tf) = &self.transfer_function {
            scene.transfer_function = TransferFunction::preset(tf)
                .ok_or_else(|| SceneUpdateError::UnknownTransferFunction(tf.clone()))?;
        }
        scene.viewport = Viewport {
            width: self.viewport[0],
            height: self.viewport[1],
        };
        if let Some(a) = self.camera_azimuth_deg {
            scene.camera.azimuth_deg = a;
        }
        if let Some(e) = self.camera_elevation_deg {
            scene.camera.elevation_deg = e;
        }
        if let Some(k) = self.extinction {
            for p in &mut scene.transfer_function.points {
                p.extinction = Some(k);
            }
        }
        if let Some(lights) = &self.lights {
            scene.lights.clone_from(lights);
        }
        if let (Some(d), Some(light)) = (self.light_dir, scene.lights.first_mut()) {
            light.direction = d;
        }
        Ok(scene)
    }

    /// The renderer's scene of a frame rendered with the controller's `settings`.
    pub fn resolve(&self, settings: &Settings) -> Result<Scene, SceneUpdateError> {
        let mut scene = self.preset_scene()?;
        settings.apply(&mut scene);
        scene
            .validate()
            .map_err(|e| SceneUpdateError::from_scene(e, self))?;
        Ok(scene)
    }

    /// Checks the whole request: the stream's own knobs here, everything about the picture by
    /// the renderer's [`Scene::validate`].
    pub fn validate(&self) -> Result<(), SceneUpdateError> {
        let b = self.latency_budget_s;
        if !(b.is_finite() && b > 0.0 && b <= MAX_LATENCY_BUDGET_S) {
            return Err(SceneUpdateError::LatencyBudget(b));
        }
        if let Some(e) = self.max_error_mad_covered
            && !(e.is_finite() && e > 0.0 && e <= MAX_ERROR_MAD_COVERED)
        {
            return Err(SceneUpdateError::MaxError(e));
        }
        let mut scene = self.preset_scene()?;
        // A light direction is checked even where the scene has no light to aim.
        if let (Some(d), true) = (self.light_dir, scene.lights.is_empty()) {
            scene.lights.push(Light {
                direction: d,
                ..Light::default()
            });
        }
        scene
            .validate()
            .map_err(|e| SceneUpdateError::from_scene(e, self))
    }

    /// Applies `update` to a copy, checks it, and returns it normalised (unit light direction,
    /// azimuth in [0, 360)); or the first reason it is invalid.
    pub fn updated(&self, update: &SceneUpdate) -> Result<SceneRequest, SceneUpdateError> {
        let mut s = self.clone();
        let u = update.clone();
        s.preset = u.preset.unwrap_or(s.preset);
        s.transfer_function = u.transfer_function.or(s.transfer_function);
        s.method = u.method.unwrap_or(s.method);
        s.extinction = u.extinction.unwrap_or(s.extinction);
        if let Some(lights) = u.lights {
            // New lights replace the direction the first one was given, unless set with them.
            s.lights = lights;
            s.light_dir = None;
        }
        s.light_dir = u.light_dir.or(s.light_dir);
        s.camera_azimuth_deg = u.camera_azimuth_deg.or(s.camera_azimuth_deg);
        s.camera_elevation_deg = u.camera_elevation_deg.or(s.camera_elevation_deg);
        s.viewport = u.viewport.unwrap_or(s.viewport);
        s.latency_budget_s = u.latency_budget_s.unwrap_or(s.latency_budget_s);
        s.max_error_mad_covered = u.max_error_mad_covered.unwrap_or(s.max_error_mad_covered);
        s.validate()?;
        let unit = |l: &mut [f32; 3]| {
            let n = l.iter().map(|c| c * c).sum::<f32>().sqrt();
            l.iter_mut().for_each(|c| *c /= n);
        };
        if let Some(l) = &mut s.light_dir {
            unit(l);
        }
        for l in s.lights.iter_mut().flatten() {
            unit(&mut l.direction);
        }
        if let Some(a) = &mut s.camera_azimuth_deg {
            *a = a.rem_euclid(360.0);
        }
        Ok(s)
    }
}

/// The [`SceneRequest`] of every stream: the configured default until the operator changes it.
#[derive(Debug)]
pub struct Scenes {
    default: SceneRequest,
    changed: Mutex<BTreeMap<String, SceneRequest>>,
}

impl Scenes {
    pub fn new(default: SceneRequest) -> Self {
        Scenes {
            default,
            changed: Mutex::new(BTreeMap::new()),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, BTreeMap<String, SceneRequest>> {
        // Every write replaces a whole, validated request: a panic elsewhere cannot leave one
        // half-written.
        self.changed.lock().unwrap_or_else(|p| p.into_inner())
    }

    pub fn get(&self, stream: &str) -> SceneRequest {
        self.lock()
            .get(stream)
            .cloned()
            .unwrap_or_else(|| self.default.clone())
    }

    /// Applies `update` to the stream's request; on error nothing changes.
    pub fn update(
        &self,
        stream: &str,
        update: &SceneUpdate,
    ) -> Result<SceneRequest, SceneUpdateError> {
        let mut g = self.lock();
        let current = g.get(stream).unwrap_or(&self.default);
        let new = current.updated(update)?;
        g.insert(stream.to_owned(), new.clone());
        Ok(new)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn json_spells_methods_in_snake_case_and_reads_both() {
        for m in Method::ALL {
            let s = Settings {
                method: m,
                slice_distance: 1.0,
                subsamples: 0,
            };
            let json = serde_json::to_value(s).unwrap();
            assert_eq!(json["method"], m.snake_name());
            assert!(!json["method"].as_str().unwrap().contains('-'));
            for spelling in [m.name(), m.snake_name()] {
                let back: MethodChoice = serde_json::from_value(
                    serde_json::json!({"mode": "fixed", "method": spelling}),
                )
                .unwrap();
                assert_eq!(back, MethodChoice::Fixed(m), "{spelling}");
            }
        }
        assert!(
            serde_json::from_str::<MethodChoice>(r#"{"mode":"fixed","method":"phong"}"#).is_err()
        );
    }

    #[test]
    fn resolve_applies_overrides_and_settings() {
        let r = SceneRequest {
            preset: "shell".into(),
            transfer_function: Some("sharp".into()),
            camera_azimuth_deg: Some(45.0),
            viewport: [64, 48],
            ..SceneRequest::default()
        };
        let s = Settings {
            method: Method::PiScs,
            slice_distance: 0.5,
            subsamples: 3,
        };
        let scene = r.resolve(&s).unwrap();
        assert_eq!(Settings::of(&scene), s);
        assert_eq!(scene.camera.azimuth_deg, 45.0);
        assert_eq!((scene.viewport.width, scene.viewport.height), (64, 48));
        assert_eq!(scene.transfer_function.name, "sharp");
        // The controller's settings are checked by the renderer's ranges too.
        let bad = Settings {
            subsamples: renderer::scene::MAX_SUBSAMPLES + 1,
            ..s
        };
        assert!(matches!(
            r.resolve(&bad),
            Err(SceneUpdateError::Scene {
                field: "subsamples",
                ..
            })
        ));
    }

    #[test]
    fn bad_updates_leave_scene_unchanged_and_name_the_field() {
        let scenes = Scenes::new(SceneRequest::default());
        let before = scenes.get("s");
        let parse = |json: &str| serde_json::from_str::<SceneUpdate>(json).unwrap();
        let mut bad: Vec<(SceneUpdate, &str)> = [
            (r#"{"preset":"nope"}"#, "unknown scene preset"),
            (
                r#"{"transfer_function":"rainbow"}"#,
                "unknown transfer-function preset",
            ),
            (r#"{"light_dir":[0,0,0]}"#, "light_dir"),
            (r#"{"camera_azimuth_deg":1e6}"#, "camera_azimuth_deg"),
            (r#"{"viewport":[0,10]}"#, "viewport"),
            (r#"{"latency_budget_s":-1}"#, "latency budget"),
            (r#"{"max_error_mad_covered":0}"#, "max_error_mad_covered"),
            (r#"{"extinction":[-0.1,1,1]}"#, "extinction"),
            (r#"{"lights":[{},{},{},{},{}]}"#, "lights"),
            (r#"{"lights":[{"direction":[0,0,0]}]}"#, "lights"),
            (r#"{"lights":[{"intensity":-1}]}"#, "lights"),
            // A valid field beside an invalid one: nothing of it is applied.
            (
                r#"{"light_dir":[1,0,0],"preset":"nope"}"#,
                "unknown scene preset",
            ),
        ]
        .into_iter()
        .map(|(json, what)| (parse(json), what))
        .collect();
        // Just beyond each limit, and what JSON cannot carry.
        let one = |set: fn(&mut SceneUpdate)| {
            let mut u = SceneUpdate::default();
            set(&mut u);
            u
        };
        bad.extend([
            (
                one(|u| u.camera_elevation_deg = Some(renderer::scene::MAX_ELEVATION_DEG + 1.0)),
                "camera_elevation_deg",
            ),
            (
                one(|u| u.viewport = Some([10, renderer::scene::MAX_VIEWPORT + 1])),
                "viewport",
            ),
            (
                one(|u| u.max_error_mad_covered = Some(Some(MAX_ERROR_MAD_COVERED * 2.0))),
                "max_error_mad_covered",
            ),
            (
                one(|u| u.latency_budget_s = Some(f64::NAN)),
                "latency budget",
            ),
            (
                one(|u| u.light_dir = Some([f32::INFINITY, 0.0, 0.0])),
                "light_dir",
            ),
            (
                one(|u| u.camera_azimuth_deg = Some(f32::NAN)),
                "camera_azimuth_deg",
            ),
        ]);
        for (u, what) in &bad {
            let e = scenes.update("s", u).unwrap_err();
            assert!(e.to_string().contains(what), "{u:?}: {e}");
            assert_eq!(scenes.get("s"), before, "{u:?} changed the scene");
        }
        let ok = scenes
            .update(
                "s",
                &SceneUpdate {
                    light_dir: Some([0.0, 0.0, 2.0]),
                    viewport: Some([64, 48]),
                    camera_azimuth_deg: Some(-90.0),
                    camera_elevation_deg: Some(renderer::scene::MAX_ELEVATION_DEG),
                    max_error_mad_covered: Some(Some(0.01)),
                    ..Default::default()
                },
            )
            .unwrap();
        assert_eq!(ok.light_dir, Some([0.0, 0.0, 1.0]));
        assert_eq!(ok.viewport, [64, 48]);
        assert_eq!(ok.camera_azimuth_deg, Some(270.0));
        assert_eq!(ok.max_error_mad_covered, Some(0.01));
        assert_eq!(scenes.get("s"), ok);
        assert_eq!(scenes.get("other"), SceneRequest::default());
    }

    #[test]
    fn lights_and_extinction_reach_the_renderer_scene() {
        let scenes = Scenes::new(SceneRequest::default());
        let parse = |json: &str| serde_json::from_str::<SceneUpdate>(json).unwrap();
        let settings = Settings::of(&Scene::default());
        // The preset's one light, aimed by light_dir.
        let r = scenes
            .update("s", &parse(r#"{"light_dir":[0,0,2]}"#))
            .unwrap();
        let scene = r.resolve(&settings).unwrap();
        assert_eq!(scene.lights.len(), 1);
        assert_eq!(scene.lights[0].direction, [0.0, 0.0, 1.0]);
        // Two lights replace it (and the direction light_dir gave); directions are normalised.
        let r = scenes
            .update(
                "s",
                &parse(
                    r#"{"lights":[{"direction":[0,3,4],"color":[1,0.5,0.2]},{"direction":[0,0,-1],"intensity":0.5,"softness_deg":40}],
                        "extinction":[0.4,0.8,1]}"#,
                ),
            )
            .unwrap();
        assert_eq!(r.light_dir, None);
        let scene = r.resolve(&settings).unwrap();
        assert_eq!(scene.lights.len(), 2);
        assert_eq!(scene.lights[0].direction, [0.0, 0.6, 0.8]);
        assert_eq!(scene.lights[0].color, [1.0, 0.5, 0.2]);
        assert_eq!(scene.lights[1].intensity, 0.5);
        assert_eq!(scene.lights[1].softness_deg, 40.0);
        assert!(scene.transfer_function.is_chromatic());
        // light_dir then aims the first of them.
        let r = scenes
            .update("s", &parse(r#"{"light_dir":[1,0,0]}"#))
            .unwrap();
        let scene = r.resolve(&settings).unwrap();
        assert_eq!(scene.lights[0].direction, [1.0, 0.0, 0.0]);
        assert_eq!(scene.lights[1].direction, [0.0, 0.0, -1.0]);
        // A bad light names `lights`, a bad first direction from light_dir names `light_dir`.
        let e = scenes
            .update("s", &parse(r#"{"light_dir":[0,0,0]}"#))
            .unwrap_err();
        assert!(e.to_string().starts_with("light_dir"), "{e}");
        // No lights at all: ambient only; null goes back to the preset's.
        let r = scenes.update("s", &parse(r#"{"lights":[]}"#)).unwrap();
        assert!(r.resolve(&settings).unwrap().lights.is_empty());
        let r = scenes
            .update("s", &parse(r#"{"lights":null,"extinction":null}"#))
            .unwrap();
        let scene = r.resolve(&settings).unwrap();
        assert_eq!(scene.lights, Scene::builtin("heart").unwrap().lights);
        assert!(!scene.transfer_function.is_chromatic());
        // A misspelt light field is refused by the JSON reader.
        assert!(serde_json::from_str::<SceneUpdate>(r#"{"lights":[{"intensty":1}]}"#).is_err());
        // Older bodies and files (one light by direction, no new fields) read as before.
        let old: SceneRequest = serde_json::from_str(
            r#"{"preset":"shell","light_dir":[0,0,1],"viewport":[64,64],"latency_budget_s":0.1}"#,
        )
        .unwrap();
        assert_eq!(old.lights, None);
        assert_eq!(old.resolve(&settings).unwrap().lights.len(), 1);
    }

    #[test]
    fn scene_update_json_null_clears_bound() {
        let u: SceneUpdate = serde_json::from_str(r#"{"max_error_mad_covered": null}"#).unwrap();
        assert_eq!(u.max_error_mad_covered, Some(None));
        let u: SceneUpdate = serde_json::from_str(r#"{}"#).unwrap();
        assert_eq!(u.max_error_mad_covered, None);
        // The all-pixel bound of before is refused by name, not taken for the new one.
        let e = serde_json::from_str::<SceneUpdate>(r#"{"max_error_mad": 0.02}"#).unwrap_err();
        assert!(e.to_string().contains("max_error_mad"), "{e}");
        let u: SceneUpdate =
            serde_json::from_str(r#"{"method": {"mode": "fixed", "method": "scs"}}"#).unwrap();
        assert_eq!(u.method, Some(MethodChoice::Fixed(Method::Scs)));
        assert!(serde_json::from_str::<SceneUpdate>(r#"{"bogus": 1}"#).is_err());
    }
}
