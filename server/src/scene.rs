//! The render knobs the controller turns and the per-stream scene the user edits.
//!
//! The server keeps its own small, serialisable vocabulary here ([`Method`], [`Settings`],
//! [`StreamScene`], [`SceneUpdate`]) so that the controller, the statistics and the dashboard's
//! JSON do not depend on the renderer's internal types; `render.rs` maps them onto the renderer.

use serde::{Deserialize, Serialize};
use thiserror::Error;

/// Illumination / compositing method, as the renderer offers them.
///
/// `PiIcs` and `PiScs` are the pre-integrated variants: "pre-integration on" is a method choice,
/// so the controller's candidate list covers it without a separate switch.
///
/// Two spellings: the renderer's scene files and the CLI use kebab-case ([`Method::cli_name`],
/// `pi-ics`); the JSON API, `/metrics` and the frontier file keep snake_case ([`Method::name`],
/// `pi_ics`) so existing clients and files stay valid. Parsing and deserialising accept both.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    Raycast,
    #[serde(alias = "raycast-phong")]
    RaycastPhong,
    Ics,
    Scs,
    #[serde(alias = "pi-ics")]
    PiIcs,
    #[serde(alias = "pi-scs")]
    PiScs,
}

impl Method {
    pub const ALL: [Method; 6] = [
        Method::Raycast,
        Method::RaycastPhong,
        Method::Ics,
        Method::Scs,
        Method::PiIcs,
        Method::PiScs,
    ];

    pub const fn name(self) -> &'static str {
        match self {
            Method::Raycast => "raycast",
            Method::RaycastPhong => "raycast_phong",
            Method::Ics => "ics",
            Method::Scs => "scs",
            Method::PiIcs => "pi_ics",
            Method::PiScs => "pi_scs",
        }
    }

    /// The renderer's (kebab-case) name, as the CLI and scene files spell it.
    pub const fn cli_name(self) -> &'static str {
        match self {
            Method::Raycast => "raycast",
            Method::RaycastPhong => "raycast-phong",
            Method::Ics => "ics",
            Method::Scs => "scs",
            Method::PiIcs => "pi-ics",
            Method::PiScs => "pi-scs",
        }
    }

    /// Either spelling: `pi-ics` (the renderer's) or `pi_ics` (the JSON API's).
    pub fn parse(s: &str) -> Option<Method> {
        Method::ALL
            .into_iter()
            .find(|m| m.cli_name() == s || m.name() == s)
    }

    /// Whether the method uses pre-integrated transfer-function tables.
    pub const fn pre_integrated(self) -> bool {
        matches!(self, Method::PiIcs | Method::PiScs)
    }

    /// Whether the method's light propagation takes `subsamples` into account (SCS family).
    pub const fn uses_subsamples(self) -> bool {
        matches!(self, Method::Scs | Method::PiScs)
    }
}

impl std::fmt::Display for Method {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The quality knobs of one frame: what the controller decides.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Settings {
    pub method: Method,
    /// Distance between slices (or ray samples) in voxel units, as the renderer's
    /// `Scene::slice_distance`.
    pub slice_distance: f32,
    /// Tissue samples per slab: `n + 1` for SCS / PI-SCS, whose renderer `Scene::subsamples`
    /// is `n`; 1 for the other methods (the frontier file's convention).
    pub subsamples: u32,
}

impl Settings {
    pub fn pre_integration(&self) -> bool {
        self.method.pre_integrated()
    }
}

impl std::fmt::Display for Settings {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} d={:.3} n={}",
            self.method, self.slice_distance, self.subsamples
        )
    }
}

/// Whether the controller may pick the method or the user fixed it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case", tag = "mode", content = "method")]
pub enum MethodChoice {
    /// The controller picks among every method on the frontier.
    #[default]
    Auto,
    /// Only points of this method are candidates; the controller still picks `d` and `n`.
    Fixed(Method),
}

/// Upper bound on the viewport side, so a scene update cannot ask for a frame that exhausts
/// memory (4096² RGBA f32 is 256 MiB).
pub const MAX_VIEWPORT_SIDE: u32 = 4096;

/// Longest accepted latency budget: beyond ten seconds a "live" view is not live.
pub const MAX_LATENCY_BUDGET_S: f64 = 10.0;

/// The user-editable scene of one stream. Every field has a sensible default so a stream that
/// nobody configured renders the beating heart preset; `None` fields take the preset's value.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StreamScene {
    /// Name of a renderer scene preset (`renderer::Scene::builtin`): TF, camera and light.
    pub preset: String,
    /// Transfer-function preset name (`renderer::TransferFunction::preset`) replacing the
    /// scene preset's.
    pub transfer_function: Option<String>,
    pub method: MethodChoice,
    /// Light direction in view space (towards the light); normalised on update.
    pub light_dir: Option<[f32; 3]>,
    /// Camera orbit around the volume centre, degrees.
    pub camera_azimuth_deg: Option<f32>,
    pub camera_elevation_deg: Option<f32>,
    /// Output image size in pixels.
    pub viewport: [u32; 2],
    /// The longest acceptable time from arrival to frame ready; the deadline is
    /// `min(inter-arrival period, latency_budget_s)`.
    pub latency_budget_s: f64,
    /// Minimum accuracy as the largest acceptable frontier error (mean absolute difference to
    /// the reference render); `None` accepts every point. This bounds `d` from above.
    pub max_error_mad: Option<f64>,
}

impl Default for StreamScene {
    fn default() -> Self {
        StreamScene {
            preset: "heart".to_owned(),
            transfer_function: None,
            method: MethodChoice::Auto,
            light_dir: None,
            camera_azimuth_deg: None,
            camera_elevation_deg: None,
            viewport: [256, 256],
            latency_budget_s: 0.1,
            max_error_mad: None,
        }
    }
}

/// The preset names a renderer knows (`None`: accept any name, as the synthetic renderer does).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Presets {
    pub scenes: Option<Vec<String>>,
    pub transfer_functions: Option<Vec<String>>,
}

impl Presets {
    fn knows(list: &Option<Vec<String>>, name: &str) -> bool {
        list.as_ref().is_none_or(|l| l.iter().any(|x| x == name))
    }
}

/// Why a scene update was refused. The running scene is left unchanged on every error.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum SceneError {
    #[error("unknown scene preset {0:?}")]
    UnknownPreset(String),
    #[error("unknown transfer-function preset {0:?}")]
    UnknownTransferFunction(String),
    #[error("light direction {0:?} must be finite and not zero")]
    LightDirection([f32; 3]),
    #[error("camera angle {0} must be finite")]
    CameraAngle(f32),
    #[error("viewport {0:?} must be between 1 and {MAX_VIEWPORT_SIDE} pixels per side")]
    Viewport([u32; 2]),
    #[error("latency budget {0} s must be in (0, {MAX_LATENCY_BUDGET_S}]")]
    LatencyBudget(f64),
    #[error("minimum accuracy (max error) {0} must be finite and positive")]
    MaxError(f64),
    #[error("unknown stream {0:?}")]
    UnknownStream(String),
}

/// A partial scene change: every `Some` field replaces the current value.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SceneUpdate {
    pub preset: Option<String>,
    pub transfer_function: Option<String>,
    pub method: Option<MethodChoice>,
    pub light_dir: Option<[f32; 3]>,
    pub camera_azimuth_deg: Option<f32>,
    pub camera_elevation_deg: Option<f32>,
    pub viewport: Option<[u32; 2]>,
    pub latency_budget_s: Option<f64>,
    /// `Some(None)` clears the bound (JSON `null`), `Some(Some(x))` sets it.
    #[serde(default, with = "double_option")]
    pub max_error_mad: Option<Option<f64>>,
}

mod double_option {
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    pub fn serialize<S: Serializer>(v: &Option<Option<f64>>, s: S) -> Result<S::Ok, S::Error> {
        match v {
            None => s.serialize_none(),
            Some(inner) => inner.serialize(s),
        }
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Option<Option<f64>>, D::Error> {
        Option::<f64>::deserialize(d).map(Some)
    }
}

impl StreamScene {
    /// Checks every field's range (the same rules as an update).
    pub fn validate(&self) -> Result<(), SceneError> {
        let all = SceneUpdate {
            preset: None,
            transfer_function: None,
            method: Some(self.method),
            light_dir: self.light_dir,
            camera_azimuth_deg: self.camera_azimuth_deg,
            camera_elevation_deg: self.camera_elevation_deg,
            viewport: Some(self.viewport),
            latency_budget_s: Some(self.latency_budget_s),
            max_error_mad: Some(self.max_error_mad),
        };
        self.updated(&all, &Presets::default()).map(|_| ())
    }

    /// Applies `update` to a copy and returns it, or the first reason it is invalid.
    /// `presets` are the names the renderer knows.
    pub fn updated(
        &self,
        update: &SceneUpdate,
        presets: &Presets,
    ) -> Result<StreamScene, SceneError> {
        let mut s = self.clone();
        if let Some(p) = &update.preset {
            if !Presets::knows(&presets.scenes, p) {
                return Err(SceneError::UnknownPreset(p.clone()));
            }
            s.preset = p.clone();
        }
        if let Some(t) = &update.transfer_function {
            if !Presets::knows(&presets.transfer_functions, t) {
                return Err(SceneError::UnknownTransferFunction(t.clone()));
            }
            s.transfer_function = Some(t.clone());
        }
        if let Some(m) = update.method {
            s.method = m;
        }
        if let Some(l) = update.light_dir {
            let n = (l[0] * l[0] + l[1] * l[1] + l[2] * l[2]).sqrt();
            if !n.is_finite() || n < 1e-6 {
                return Err(SceneError::LightDirection(l));
            }
            s.light_dir = Some([l[0] / n, l[1] / n, l[2] / n]);
        }
        if let Some(a) = update.camera_azimuth_deg {
            if !a.is_finite() {
                return Err(SceneError::CameraAngle(a));
            }
            s.camera_azimuth_deg = Some(a.rem_euclid(360.0));
        }
        if let Some(e) = update.camera_elevation_deg {
            if !e.is_finite() {
                return Err(SceneError::CameraAngle(e));
            }
            s.camera_elevation_deg = Some(e.clamp(-89.0, 89.0));
        }
        if let Some(v) = update.viewport {
            if v.iter().any(|&x| x == 0 || x > MAX_VIEWPORT_SIDE) {
                return Err(SceneError::Viewport(v));
            }
            s.viewport = v;
        }
        if let Some(b) = update.latency_budget_s {
            if !(b.is_finite() && b > 0.0 && b <= MAX_LATENCY_BUDGET_S) {
                return Err(SceneError::LatencyBudget(b));
            }
            s.latency_budget_s = b;
        }
        if let Some(e) = update.max_error_mad {
            if let Some(x) = e
                && !(x.is_finite() && x > 0.0)
            {
                return Err(SceneError::MaxError(x));
            }
            s.max_error_mad = e;
        }
        Ok(s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn method_names_round_trip() {
        for m in Method::ALL {
            assert_eq!(Method::parse(m.name()), Some(m));
            let json = serde_json::to_string(&m).unwrap();
            assert_eq!(json, format!("\"{}\"", m.name()));
        }
        assert_eq!(Method::parse("phong"), None);
    }

    #[test]
    fn kebab_and_snake_spellings_both_parse_and_deserialise() {
        let pairs = [
            ("raycast-phong", "raycast_phong", Method::RaycastPhong),
            ("pi-ics", "pi_ics", Method::PiIcs),
            ("pi-scs", "pi_scs", Method::PiScs),
            ("ics", "ics", Method::Ics),
        ];
        for (kebab, snake, m) in pairs {
            assert_eq!(m.cli_name(), kebab);
            assert_eq!(Method::parse(kebab), Some(m));
            assert_eq!(Method::parse(snake), Some(m));
            for s in [kebab, snake] {
                let back: Method = serde_json::from_str(&format!("\"{s}\"")).unwrap();
                assert_eq!(back, m);
            }
        }
        assert_eq!(Method::parse("pi-ICS"), None);
        assert_eq!(Method::parse("raycast phong"), None);
    }

    #[test]
    fn bad_updates_leave_scene_unchanged() {
        let s = StreamScene::default();
        let known = &Presets {
            scenes: Some(vec!["heart".into()]),
            transfer_functions: Some(vec!["tissue".into()]),
        };
        let bad = [
            SceneUpdate {
                preset: Some("nope".into()),
                ..Default::default()
            },
            SceneUpdate {
                transfer_function: Some("rainbow".into()),
                ..Default::default()
            },
            SceneUpdate {
                light_dir: Some([0.0; 3]),
                ..Default::default()
            },
            SceneUpdate {
                camera_azimuth_deg: Some(f32::INFINITY),
                ..Default::default()
            },
            SceneUpdate {
                viewport: Some([0, 10]),
                ..Default::default()
            },
            SceneUpdate {
                viewport: Some([10, MAX_VIEWPORT_SIDE + 1]),
                ..Default::default()
            },
            SceneUpdate {
                latency_budget_s: Some(-1.0),
                ..Default::default()
            },
            SceneUpdate {
                latency_budget_s: Some(f64::NAN),
                ..Default::default()
            },
            SceneUpdate {
                max_error_mad: Some(Some(0.0)),
                ..Default::default()
            },
        ];
        for u in &bad {
            assert!(s.updated(u, known).is_err(), "{u:?} accepted");
        }
        let ok = s
            .updated(
                &SceneUpdate {
                    light_dir: Some([0.0, 0.0, 2.0]),
                    viewport: Some([64, 48]),
                    max_error_mad: Some(Some(0.01)),
                    ..Default::default()
                },
                known,
            )
            .unwrap();
        assert_eq!(ok.light_dir, Some([0.0, 0.0, 1.0]));
        assert_eq!(ok.viewport, [64, 48]);
        assert_eq!(ok.max_error_mad, Some(0.01));
    }

    #[test]
    fn scene_update_json_null_clears_bound() {
        let u: SceneUpdate = serde_json::from_str(r#"{"max_error_mad": null}"#).unwrap();
        assert_eq!(u.max_error_mad, Some(None));
        let u: SceneUpdate = serde_json::from_str(r#"{}"#).unwrap();
        assert_eq!(u.max_error_mad, None);
        let u: SceneUpdate =
            serde_json::from_str(r#"{"method": {"mode": "fixed", "method": "scs"}}"#).unwrap();
        assert_eq!(u.method, Some(MethodChoice::Fixed(Method::Scs)));
        assert!(serde_json::from_str::<SceneUpdate>(r#"{"bogus": 1}"#).is_err());
    }
}
