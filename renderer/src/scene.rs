//! The scene description: what is rendered and how (method, slicing, transfer function, camera,
//! light, crop box, background). It is plain data (serde + TOML) so that the server, the CLI and
//! the trade study share one format; [`Scene::validate`] is the single place that decides which
//! values are allowed, and its error names the field and the allowed range.

use serde::{Deserialize, Serialize};
use std::path::Path;
use std::str::FromStr;
use thiserror::Error;

/// Largest viewport edge accepted by scene validation (pixels): a 4096² frame is 256 MiB of linear
/// RGBA f32, the most one scene (a file, or a live update from the server's API) may make the
/// renderer allocate. The GPU path additionally checks the adapter's maximum 2-D texture size (a
/// [`crate::RenderError::DeviceLimit`]).
pub const MAX_VIEWPORT: u32 = 4096;
/// Smallest slice distance in voxel units (0.01 gives ~15,000 slices on a 128³ diagonal).
pub const MIN_SLICE_DISTANCE: f32 = 0.01;
/// Largest slice distance in voxel units.
pub const MAX_SLICE_DISTANCE: f32 = 8.0;
/// Largest number of SCS / PI-SCS subsamples per slab.
pub const MAX_SUBSAMPLES: u32 = 16;
/// Largest number of TF control points.
pub const MAX_TF_POINTS: usize = 256;
/// Largest number of lights in a scene: each has its own light buffer set (two buffers per
/// light and band on the CPU path, five slots per light on the GPU), so the limit bounds the
/// light memory at four times one light's.
pub const MAX_LIGHTS: usize = 4;
/// Largest per-channel light extinction of a TF control point, relative to the extinction of
/// its opacity (`τ_c = k_c · τ(α_ref)`): ten times is already an opaque wall for that channel
/// wherever the tissue is visible at all.
pub const MAX_EXTINCTION: f32 = 10.0;

/// Why a scene is not acceptable. `field` is the TOML path of the offending value.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum SceneError {
    #[error("scene field `{field}`: {message}")]
    Invalid { field: String, message: String },
    #[error("scene TOML: {0}")]
    Parse(String),
    #[error("scene file {path}: {message}")]
    Io { path: String, message: String },
}

impl SceneError {
    fn invalid(field: &str, message: impl Into<String>) -> Self {
        SceneError::Invalid {
            field: field.to_string(),
            message: message.into(),
        }
    }
}

/// Rendering method (ILLUMINATION.md).
///
/// Spelled kebab-case ([`Method::name`], `pi-ics`) in scene files and on command lines; the
/// snake_case spelling (`pi_ics`) of the server's JSON API and older frontier files is accepted
/// wherever a method is read, by [`FromStr`] and by serde.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize, Default,
)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// Front-to-back ray marching at step `d`, TF colour only.
    Raycast,
    /// Ray marching with central-difference gradients and Blinn–Phong.
    #[serde(alias = "raycast_phong")]
    RaycastPhong,
    /// Instant convolution shadows: one sample per slab.
    #[default]
    Ics,
    /// Supersampled convolution shadows: `n` tissue subsamples per slab.
    Scs,
    /// Pre-integrated ICS: one pre-integrated segment per slab.
    #[serde(alias = "pi_ics")]
    PiIcs,
    /// Pre-integrated SCS: `n + 1` pre-integrated segments per slab.
    #[serde(alias = "pi_scs")]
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

    pub fn name(self) -> &'static str {
        match self {
            Method::Raycast => "raycast",
            Method::RaycastPhong => "raycast-phong",
            Method::Ics => "ics",
            Method::Scs => "scs",
            Method::PiIcs => "pi-ics",
            Method::PiScs => "pi-scs",
        }
    }

    /// The snake_case spelling (`pi_ics`): the server's JSON API, `/metrics`, its config file
    /// and the frontier file write methods so ([`snake_case_method`]).
    pub fn snake_name(self) -> &'static str {
        match self {
            Method::Raycast => "raycast",
            Method::RaycastPhong => "raycast_phong",
            Method::Ics => "ics",
            Method::Scs => "scs",
            Method::PiIcs => "pi_ics",
            Method::PiScs => "pi_scs",
        }
    }

    /// Whether the method propagates light through slices (the ICS family).
    pub fn is_slice_based(self) -> bool {
        !matches!(self, Method::Raycast | Method::RaycastPhong)
    }

    pub fn is_preintegrated(self) -> bool {
        matches!(self, Method::PiIcs | Method::PiScs)
    }

    /// Subsamples actually used: ICS and PI-ICS ignore `n`.
    pub fn effective_subsamples(self, n: u32) -> u32 {
        match self {
            Method::Scs | Method::PiScs => n,
            _ => 0,
        }
    }
}

impl std::fmt::Display for Method {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Method {
    type Err = SceneError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Method::ALL
            .into_iter()
            .find(|m| m.name() == s || m.snake_name() == s)
            .ok_or_else(|| {
                SceneError::invalid(
                    "method",
                    format!("unknown method {s:?}; allowed: {}", names(Method::ALL)),
                )
            })
    }
}

/// Serde adapter for a [`Method`] field written in snake_case ([`Method::snake_name`]) and read
/// in either spelling: `#[serde(with = "renderer::scene::snake_case_method")]`.
pub mod snake_case_method {
    use super::Method;
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(m: &Method, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(m.snake_name())
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Method, D::Error> {
        Method::deserialize(d)
    }
}

/// The quality knobs of one frame, the ones the speed/accuracy trade is measured over and the
/// server's controller turns: method, slice distance and sub-samples.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Settings {
    #[serde(with = "snake_case_method")]
    pub method: Method,
    /// [`Scene::slice_distance`] (voxels).
    pub slice_distance: f32,
    /// [`Scene::subsamples`], `n` (0 for the methods that ignore it).
    pub subsamples: u32,
}

impl Settings {
    /// The settings a scene carries.
    pub fn of(scene: &Scene) -> Settings {
        Settings {
            method: scene.method,
            slice_distance: scene.slice_distance,
            subsamples: scene.method.effective_subsamples(scene.subsamples),
        }
    }

    /// Writes the settings into a scene.
    pub fn apply(&self, scene: &mut Scene) {
        scene.method = self.method;
        scene.slice_distance = self.slice_distance;
        scene.subsamples = self.subsamples;
    }
}

impl std::fmt::Display for Settings {
    /// `pi_scs d=1.500 n=2`.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} d={:.3} n={}",
            self.method.snake_name(),
            self.slice_distance,
            self.subsamples
        )
    }
}

/// `a, b, c`: the names of `all`, for the messages that list what is allowed.
fn names<T: std::fmt::Display>(all: impl IntoIterator<Item = T>) -> String {
    all.into_iter()
        .map(|x| x.to_string())
        .collect::<Vec<_>>()
        .join(", ")
}

/// Fidelity mode: the model of ILLUMINATION.md, or the paper's exact formulas.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Fidelity {
    /// Self-attenuation in the slab, oblique light path `d/|l_z|`, "local" SCS light.
    #[default]
    Default,
    /// The paper: light at the slab front, light path `d`, SCS light lerped between buffers.
    Paper,
}

impl Fidelity {
    pub const ALL: [Fidelity; 2] = [Fidelity::Default, Fidelity::Paper];

    /// The name in scene files, on command lines and in the trade study's tables.
    pub fn name(self) -> &'static str {
        match self {
            Fidelity::Default => "default",
            Fidelity::Paper => "paper",
        }
    }
}

impl std::fmt::Display for Fidelity {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Fidelity {
    type Err = SceneError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Fidelity::ALL
            .into_iter()
            .find(|f| f.name() == s)
            .ok_or_else(|| {
                SceneError::invalid(
                    "fidelity",
                    format!("unknown fidelity {s:?}; allowed: {}", names(Fidelity::ALL)),
                )
            })
    }
}

/// One TF control point: scalar `s` in [0, 1], linear RGB colour, opacity of a 1-voxel segment,
/// and optionally the light's extinction per channel.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControlPoint {
    pub s: f32,
    pub color: [f32; 3],
    pub alpha: f32,
    /// Chromatic extinction: the extinction the *light* meets per channel (r, g, b), relative to
    /// the extinction of `alpha` (`τ_c = k_c · τ(α)`, each `k_c` in [0, [`MAX_EXTINCTION`]]).
    /// Absent = `[1, 1, 1]`: the light is absorbed as the eye's view is (achromatic, a scalar
    /// light buffer). Tissue that lets red through further than blue (`[0.4, 0.8, 1.0]`) reddens
    /// the light with depth: coloured shadows. The eye's own transmittance stays scalar.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub extinction: Option<[f32; 3]>,
}

impl ControlPoint {
    /// A control point with achromatic extinction.
    pub fn new(s: f32, color: [f32; 3], alpha: f32) -> ControlPoint {
        ControlPoint {
            s,
            color,
            alpha,
            extinction: None,
        }
    }

    /// The light's extinction per channel relative to the opacity's (1 where not given).
    pub fn extinction_or_one(&self) -> [f32; 3] {
        self.extinction.unwrap_or([1.0; 3])
    }
}

/// Piecewise-linear transfer function over the normalised scalar.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "TfToml", into = "TfToml")]
pub struct TransferFunction {
    /// Preset name, or "custom".
    pub name: String,
    /// Control points sorted by `s`; two points with the same `s` make a step.
    pub points: Vec<ControlPoint>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct TfToml {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    preset: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    points: Option<Vec<ControlPoint>>,
}

impl TryFrom<TfToml> for TransferFunction {
    type Error = String;
    fn try_from(t: TfToml) -> Result<Self, String> {
        match (t.preset, t.points) {
            (name, Some(points)) => Ok(TransferFunction {
                name: name.unwrap_or_else(|| "custom".into()),
                points,
            }),
            (Some(name), None) => TransferFunction::preset(&name).ok_or_else(|| {
                format!(
                    "unknown transfer_function.preset {name:?}; allowed: {}",
                    TransferFunction::PRESETS.join(", ")
                )
            }),
            (None, None) => Err("transfer_function needs `preset` or `points`".into()),
        }
    }
}

impl From<TransferFunction> for TfToml {
    fn from(t: TransferFunction) -> Self {
        TfToml {
            preset: Some(t.name),
            points: Some(t.points),
        }
    }
}

fn cp(s: f32, color: [f32; 3], alpha: f32) -> ControlPoint {
    ControlPoint::new(s, color, alpha)
}

impl TransferFunction {
    /// Names accepted by [`TransferFunction::preset`].
    pub const PRESETS: [&'static str; 5] = ["tissue", "myocardium", "sharp", "soft", "skin"];

    /// Presets for normalised echo intensities (speckled tissue is bright, blood pool dark).
    pub fn preset(name: &str) -> Option<TransferFunction> {
        let points = match name {
            // Broad tissue ramp, skin-like colour.
            "tissue" => vec![
                cp(0.0, [0.0, 0.0, 0.0], 0.0),
                cp(0.18, [0.55, 0.25, 0.18], 0.0),
                cp(0.45, [0.9, 0.6, 0.45], 0.45),
                cp(1.0, [1.0, 0.9, 0.8], 0.8),
            ],
            // Myocardium: a red band of medium-high intensity.
            "myocardium" => vec![
                cp(0.0, [0.0, 0.0, 0.0], 0.0),
                cp(0.3, [0.6, 0.1, 0.08], 0.0),
                cp(0.55, [0.85, 0.3, 0.22], 0.6),
                cp(1.0, [1.0, 0.75, 0.6], 0.9),
            ],
            // A near step at 0.5: surfaces with hard edges (the aliasing-prone case).
            "sharp" => vec![
                cp(0.0, [0.0, 0.0, 0.0], 0.0),
                cp(0.48, [0.9, 0.8, 0.7], 0.0),
                cp(0.52, [0.9, 0.8, 0.7], 0.95),
                cp(1.0, [1.0, 0.95, 0.9], 0.95),
            ],
            // Wide, translucent ramp.
            "soft" => vec![
                cp(0.0, [0.0, 0.0, 0.0], 0.0),
                cp(0.1, [0.7, 0.45, 0.35], 0.0),
                cp(0.9, [1.0, 0.85, 0.75], 0.3),
                cp(1.0, [1.0, 0.9, 0.8], 0.3),
            ],
            // The tissue ramp with chromatic extinction: red light travels about three times as
            // far as blue, so light that passes through tissue reddens (the skin-like look of
            // the photo-realistic echo renderers; an RGB light buffer).
            "skin" => {
                let red = Some([0.35, 0.7, 1.0]);
                vec![
                    cp(0.0, [0.0, 0.0, 0.0], 0.0),
                    ControlPoint {
                        extinction: red,
                        ..cp(0.18, [0.7, 0.45, 0.35], 0.0)
                    },
                    ControlPoint {
                        extinction: red,
                        ..cp(0.45, [0.95, 0.75, 0.6], 0.45)
                    },
                    ControlPoint {
                        extinction: red,
                        ..cp(1.0, [1.0, 0.92, 0.85], 0.8)
                    },
                ]
            }
            _ => return None,
        };
        Some(TransferFunction {
            name: name.to_string(),
            points,
        })
    }

    /// A TF with one colour and opacity for every scalar (tests, the "constant" scene).
    pub fn constant(color: [f32; 3], alpha: f32) -> TransferFunction {
        TransferFunction {
            name: "custom".into(),
            points: vec![cp(0.0, color, alpha), cp(1.0, color, alpha)],
        }
    }

    /// Version key for caches: a hash of the control points' bits.
    pub fn version(&self) -> u64 {
        // FNV-1a over the f32 bits: stable across runs (unlike RandomState).
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        let mut eat = |x: f32| {
            for b in x.to_bits().to_le_bytes() {
                h ^= u64::from(b);
                h = h.wrapping_mul(0x0000_0100_0000_01b3);
            }
        };
        for p in &self.points {
            eat(p.s);
            p.color.iter().for_each(|&c| eat(c));
            eat(p.alpha);
            if let Some(k) = p.extinction {
                k.iter().for_each(|&c| eat(c));
            }
        }
        h
    }

    /// Whether the light is absorbed differently per channel somewhere (then, and only then, the
    /// renderer keeps an RGB light buffer).
    pub fn is_chromatic(&self) -> bool {
        self.points.iter().any(|p| {
            let k = p.extinction_or_one();
            k[0] != k[1] || k[1] != k[2]
        })
    }

    /// Whether the light's extinction differs from the eye's anywhere (a factor other than 1).
    pub fn has_light_extinction(&self) -> bool {
        self.points
            .iter()
            .any(|p| p.extinction_or_one() != [1.0; 3])
    }

    /// The light's extinction factors `k_c` at `s`, piecewise linear like [`Self::eval`].
    pub fn eval_extinction(&self, s: f32) -> [f32; 3] {
        let pts = &self.points;
        let Some(first) = pts.first() else {
            return [1.0; 3];
        };
        if s <= first.s {
            return first.extinction_or_one();
        }
        for w in pts.windows(2) {
            let (a, b) = (w[0], w[1]);
            if s <= b.s {
                let span = b.s - a.s;
                let t = if span > 0.0 { (s - a.s) / span } else { 1.0 };
                let (ka, kb) = (a.extinction_or_one(), b.extinction_or_one());
                return std::array::from_fn(|i| ka[i] + t * (kb[i] - ka[i]));
            }
        }
        pts[pts.len() - 1].extinction_or_one()
    }

    /// Colour and α_ref at `s` (piecewise linear between control points, clamped at the ends).
    pub fn eval(&self, s: f32) -> ([f32; 3], f32) {
        let pts = &self.points;
        let Some(first) = pts.first() else {
            return ([0.0; 3], 0.0);
        };
        if s <= first.s {
            return (first.color, first.alpha);
        }
        for w in pts.windows(2) {
            let (a, b) = (w[0], w[1]);
            if s <= b.s {
                let span = b.s - a.s;
                let t = if span > 0.0 { (s - a.s) / span } else { 1.0 };
                let c = std::array::from_fn(|i| a.color[i] + t * (b.color[i] - a.color[i]));
                return (c, a.alpha + t * (b.alpha - a.alpha));
            }
        }
        let last = pts[pts.len() - 1];
        (last.color, last.alpha)
    }

    fn validate(&self) -> Result<(), SceneError> {
        let f = "transfer_function.points";
        if self.points.len() < 2 || self.points.len() > MAX_TF_POINTS {
            return Err(SceneError::invalid(
                f,
                format!(
                    "needs 2..={MAX_TF_POINTS} control points, got {}",
                    self.points.len()
                ),
            ));
        }
        let mut prev = f32::NEG_INFINITY;
        for (i, p) in self.points.iter().enumerate() {
            let in01 = |x: f32| x.is_finite() && (0.0..=1.0).contains(&x);
            if !in01(p.s) || p.s < prev {
                return Err(SceneError::invalid(
                    &format!("{f}[{i}].s"),
                    format!(
                        "must be in [0, 1] and non-decreasing, got {} after {prev}",
                        p.s
                    ),
                ));
            }
            if !p.color.iter().all(|&c| in01(c)) {
                return Err(SceneError::invalid(
                    &format!("{f}[{i}].color"),
                    format!("components must be in [0, 1], got {:?}", p.color),
                ));
            }
            if !in01(p.alpha) {
                return Err(SceneError::invalid(
                    &format!("{f}[{i}].alpha"),
                    format!("must be in [0, 1], got {}", p.alpha),
                ));
            }
            if let Some(k) = p.extinction
                && !k
                    .iter()
                    .all(|&c| c.is_finite() && (0.0..=MAX_EXTINCTION).contains(&c))
            {
                return Err(SceneError::invalid(
                    &format!("{f}[{i}].extinction"),
                    format!(
                        "components must be in [0, {MAX_EXTINCTION}] (relative to the opacity's \
                         extinction; negative extinction would amplify light), got {k:?}"
                    ),
                ));
            }
            prev = p.s;
        }
        Ok(())
    }
}

impl Default for TransferFunction {
    fn default() -> Self {
        TransferFunction::preset("tissue")
            .unwrap_or_else(|| TransferFunction::constant([1.0; 3], 0.0))
    }
}

/// Orthographic (default) or perspective projection.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Projection {
    #[default]
    Orthographic,
    Perspective,
}

/// Largest camera elevation, either way (degrees): the pole itself is degenerate for an orbit
/// camera (the view's up vector is undefined there).
pub const MAX_ELEVATION_DEG: f32 = 89.0;
/// Largest camera azimuth, either way (degrees): ten turns, far beyond what a user means, so a
/// runaway value is an error rather than a silently wrapped angle.
pub const MAX_AZIMUTH_DEG: f32 = 3600.0;

/// Orbit camera around the centre of the (cropped) volume.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct Camera {
    /// Rotation about the volume's +y axis (degrees).
    pub azimuth_deg: f32,
    /// Rotation above the x–z plane (degrees, within ±[`MAX_ELEVATION_DEG`]).
    pub elevation_deg: f32,
    pub projection: Projection,
    /// Magnification: 1 fits the bounding sphere of the volume into the shorter viewport edge.
    pub zoom: f32,
    /// Perspective only: vertical field of view (degrees).
    pub fov_deg: f32,
    /// Perspective only: camera distance in bounding-sphere radii (> 1: outside the volume).
    pub distance: f32,
}

impl Default for Camera {
    fn default() -> Self {
        Camera {
            azimuth_deg: 30.0,
            elevation_deg: 20.0,
            projection: Projection::Orthographic,
            zoom: 1.0,
            fov_deg: 30.0,
            distance: 3.0,
        }
    }
}

/// One directional light. Direction is in view space (x right, y up, z towards the viewer),
/// pointing from the scene towards the light, so it stays put when the camera orbits. A light on
/// the viewer's side is propagated front to back, one behind the volume back to front; a scene
/// may mix both (each light has its own buffers).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Light {
    pub direction: [f32; 3],
    /// Linear RGB colour. Colour alone keeps a scalar light buffer (it scales the radiance);
    /// only a chromatic TF needs an RGB one.
    pub color: [f32; 3],
    pub intensity: f32,
    /// Cone softness angle φ (degrees): per-voxel blur σ₁ = tan(φ)/2 voxel.
    pub softness_deg: f32,
    /// θ_max: a light further than this from the view axis is clamped to it (degrees).
    pub max_angle_deg: f32,
    /// Henyey–Greenstein asymmetry g (0: isotropic, factor 1).
    pub phase_g: f32,
}

impl Default for Light {
    fn default() -> Self {
        Light {
            direction: [-0.4, 0.5, 0.77],
            color: [1.0; 3],
            intensity: 1.0,
            softness_deg: 20.0,
            max_angle_deg: 80.0,
            phase_g: 0.0,
        }
    }
}

/// Crop box as fractions of the volume's extent on each axis.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CropBox {
    pub min: [f32; 3],
    pub max: [f32; 3],
}

impl Default for CropBox {
    fn default() -> Self {
        CropBox {
            min: [0.0; 3],
            max: [1.0; 3],
        }
    }
}

/// Output image size in pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Viewport {
    pub width: u32,
    pub height: u32,
}

impl Default for Viewport {
    fn default() -> Self {
        Viewport {
            width: 256,
            height: 256,
        }
    }
}

/// Blinn–Phong parameters for `raycast-phong`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct Phong {
    pub diffuse: f32,
    pub specular: f32,
    pub shininess: f32,
}

impl Default for Phong {
    fn default() -> Self {
        Phong {
            diffuse: 0.8,
            specular: 0.3,
            shininess: 32.0,
        }
    }
}

/// Everything a frame needs besides the volume.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct Scene {
    pub method: Method,
    /// Slice distance `d` in voxel units (smallest spacing = 1).
    pub slice_distance: f32,
    /// SCS / PI-SCS tissue subsamples `n` per slab.
    pub subsamples: u32,
    pub fidelity: Fidelity,
    /// ε_T: eye samples of a pixel stop once its transmittance falls below this.
    pub early_termination: f32,
    /// Ambient term k_a.
    pub ambient: f32,
    /// Linear RGB background composited behind the volume.
    pub background: [f32; 3],
    pub viewport: Viewport,
    pub camera: Camera,
    pub transfer_function: TransferFunction,
    /// The directional lights, at most [`MAX_LIGHTS`], each with its own light buffers. None:
    /// ambient only, no light propagation. A TOML file gives them as `[[lights]]` tables; the
    /// single `[light]` table of older files is read as one light. A file without either has no
    /// light (`Scene::default()` and the built-ins have one).
    #[serde(
        default,
        alias = "light",
        deserialize_with = "one_or_many_lights",
        skip_serializing_if = "Vec::is_empty"
    )]
    pub lights: Vec<Light>,
    pub crop: CropBox,
    pub phong: Phong,
    /// Skip empty slabs found by the occupancy grid (exact; off only to measure what it saves).
    pub empty_space_skipping: bool,
    /// Keep RGB light buffers even where the scalar buffer is exact (achromatic absorption):
    /// the image is the same, only to measure what the scalar buffer saves.
    pub rgb_light_buffer: bool,
    /// Keep a light cell per plane pixel where a pixel is under half a voxel (by default a
    /// light cell spans the pixels that fit in a voxel, [`crate::plan::light_cell`]): the
    /// light finer than the data, only to measure what the coarser cells save and change.
    pub pixel_light_cells: bool,
}

/// `lights` as an array of tables, or one table (the `[light]` of older scene files).
fn one_or_many_lights<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Vec<Light>, D::Error> {
    struct OneOrMany;
    impl<'de> serde::de::Visitor<'de> for OneOrMany {
        type Value = Vec<Light>;
        fn expecting(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
            f.write_str("a light table or an array of light tables")
        }
        fn visit_seq<A: serde::de::SeqAccess<'de>>(self, seq: A) -> Result<Vec<Light>, A::Error> {
            Vec::<Light>::deserialize(serde::de::value::SeqAccessDeserializer::new(seq))
        }
        fn visit_map<A: serde::de::MapAccess<'de>>(self, map: A) -> Result<Vec<Light>, A::Error> {
            Light::deserialize(serde::de::value::MapAccessDeserializer::new(map)).map(|l| vec![l])
        }
    }
    d.deserialize_any(OneOrMany)
}

impl Default for Scene {
    fn default() -> Self {
        Scene {
            method: Method::Ics,
            slice_distance: 1.0,
            subsamples: 2,
            fidelity: Fidelity::Default,
            early_termination: 1.0 / 512.0,
            ambient: 0.2,
            background: [0.0; 3],
            viewport: Viewport::default(),
            camera: Camera::default(),
            transfer_function: TransferFunction::default(),
            lights: vec![Light::default()],
            crop: CropBox::default(),
            phong: Phong::default(),
            empty_space_skipping: true,
            rgb_light_buffer: false,
            pixel_light_cells: false,
        }
    }
}

impl Scene {
    /// Names accepted by [`Scene::builtin`].
    pub const BUILTINS: [&'static str; 4] = ["heart", "sphere-plane", "marschner-lobb", "shell"];

    pub fn from_toml_str(s: &str) -> Result<Scene, SceneError> {
        let scene: Scene = toml::from_str(s).map_err(|e| SceneError::Parse(e.to_string()))?;
        scene.validate()?;
        Ok(scene)
    }

    pub fn load(path: &Path) -> Result<Scene, SceneError> {
        let text = std::fs::read_to_string(path).map_err(|e| SceneError::Io {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
        Scene::from_toml_str(&text)
    }

    pub fn to_toml_string(&self) -> String {
        // Serialising plain data to TOML cannot fail for this type (no maps with non-string keys).
        toml::to_string_pretty(self).unwrap_or_default()
    }

    /// A sensible scene for each phantom / test volume.
    pub fn builtin(name: &str) -> Option<Scene> {
        let base = Scene::default();
        let scene = match name {
            "heart" => Scene {
                transfer_function: TransferFunction::preset("myocardium")?,
                // From outside, the speckled tissue of the sector hides the ventricle: cut the
                // volume along the LV's long axis (x = 0.5) and look at the cut face, the way
                // 4D echo workstations show a long-axis view. The probe apex is at z = 0.
                camera: Camera {
                    azimuth_deg: 90.0,
                    elevation_deg: 20.0,
                    zoom: 1.35,
                    ..Camera::default()
                },
                crop: CropBox {
                    min: [0.0, 0.0, 0.0],
                    max: [0.5, 1.0, 1.0],
                },
                ..base
            },
            "sphere-plane" => Scene {
                transfer_function: TransferFunction::preset("sharp")?,
                // The phantom's plate lies behind the sphere along +z (beam depth): look from −z.
                camera: Camera {
                    azimuth_deg: 195.0,
                    elevation_deg: 25.0,
                    ..Camera::default()
                },
                lights: vec![Light {
                    direction: [-0.6, 0.5, 0.62],
                    ..Light::default()
                }],
                ..base
            },
            "marschner-lobb" => Scene {
                transfer_function: TransferFunction {
                    name: "custom".into(),
                    points: vec![
                        cp(0.0, [0.0; 3], 0.0),
                        cp(0.45, [0.95, 0.85, 0.6], 0.0),
                        cp(0.55, [0.95, 0.85, 0.6], 0.9),
                        cp(1.0, [0.95, 0.85, 0.6], 0.9),
                    ],
                },
                camera: Camera {
                    azimuth_deg: 25.0,
                    elevation_deg: 30.0,
                    ..Camera::default()
                },
                ..base
            },
            "shell" => Scene {
                transfer_function: TransferFunction::preset("soft")?,
                ..base
            },
            _ => return None,
        };
        Some(scene)
    }

    /// Checks every field against its allowed range.
    pub fn validate(&self) -> Result<(), SceneError> {
        let finite_in = |field: &str, v: f32, lo: f32, hi: f32| {
            if v.is_finite() && v >= lo && v <= hi {
                Ok(())
            } else {
                Err(SceneError::invalid(
                    field,
                    format!("must be in [{lo}, {hi}], got {v}"),
                ))
            }
        };
        finite_in(
            "slice_distance",
            self.slice_distance,
            MIN_SLICE_DISTANCE,
            MAX_SLICE_DISTANCE,
        )?;
        if self.subsamples > MAX_SUBSAMPLES {
            return Err(SceneError::invalid(
                "subsamples",
                format!("must be in [0, {MAX_SUBSAMPLES}], got {}", self.subsamples),
            ));
        }
        finite_in("early_termination", self.early_termination, 0.0, 0.5)?;
        finite_in("ambient", self.ambient, 0.0, 1.0)?;
        for (i, &b) in self.background.iter().enumerate() {
            finite_in(&format!("background[{i}]"), b, 0.0, 1.0)?;
        }
        for (f, v) in [
            ("viewport.width", self.viewport.width),
            ("viewport.height", self.viewport.height),
        ] {
            if v == 0 || v > MAX_VIEWPORT {
                return Err(SceneError::invalid(
                    f,
                    format!("must be in [1, {MAX_VIEWPORT}], got {v}"),
                ));
            }
        }
        let c = &self.camera;
        finite_in(
            "camera.azimuth_deg",
            c.azimuth_deg,
            -MAX_AZIMUTH_DEG,
            MAX_AZIMUTH_DEG,
        )?;
        finite_in(
            "camera.elevation_deg",
            c.elevation_deg,
            -MAX_ELEVATION_DEG,
            MAX_ELEVATION_DEG,
        )?;
        finite_in("camera.zoom", c.zoom, 0.01, 100.0)?;
        finite_in("camera.fov_deg", c.fov_deg, 1.0, 120.0)?;
        finite_in("camera.distance", c.distance, 1.01, 100.0)?;
        self.transfer_function.validate()?;
        if self.lights.len() > MAX_LIGHTS {
            return Err(SceneError::invalid(
                "lights",
                format!("at most {MAX_LIGHTS} lights, got {}", self.lights.len()),
            ));
        }
        for (k, l) in self.lights.iter().enumerate() {
            let f = |name: &str| format!("lights[{k}].{name}");
            for (i, &v) in l.direction.iter().enumerate() {
                finite_in(&f(&format!("direction[{i}]")), v, -1e3, 1e3)?;
            }
            let n2: f32 = l.direction.iter().map(|v| v * v).sum();
            if n2 < 1e-12 {
                return Err(SceneError::invalid(
                    &f("direction"),
                    format!("must be a non-zero vector, got {:?}", l.direction),
                ));
            }
            for (i, &v) in l.color.iter().enumerate() {
                finite_in(&f(&format!("color[{i}]")), v, 0.0, 1.0)?;
            }
            finite_in(&f("intensity"), l.intensity, 0.0, 100.0)?;
            finite_in(&f("softness_deg"), l.softness_deg, 0.0, 60.0)?;
            finite_in(&f("max_angle_deg"), l.max_angle_deg, 0.0, 89.0)?;
            finite_in(&f("phase_g"), l.phase_g, -0.95, 0.95)?;
        }
        for a in 0..3 {
            finite_in(&format!("crop.min[{a}]"), self.crop.min[a], 0.0, 1.0)?;
            finite_in(&format!("crop.max[{a}]"), self.crop.max[a], 0.0, 1.0)?;
            if self.crop.max[a] <= self.crop.min[a] {
                return Err(SceneError::invalid(
                    &format!("crop.max[{a}]"),
                    format!("must be greater than crop.min[{a}] = {}", self.crop.min[a]),
                ));
            }
        }
        finite_in("phong.diffuse", self.phong.diffuse, 0.0, 1.0)?;
        finite_in("phong.specular", self.phong.specular, 0.0, 1.0)?;
        finite_in("phong.shininess", self.phong.shininess, 1.0, 1024.0)?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn toml_round_trip_and_builtins() {
        for name in Scene::BUILTINS {
            let s = Scene::builtin(name).unwrap();
            s.validate().unwrap();
            let t = s.to_toml_string();
            let back = Scene::from_toml_str(&t).unwrap();
            assert_eq!(back, s, "{name}");
        }
        assert!(Scene::builtin("nope").is_none());
    }

    #[test]
    fn example_scenes_parse() {
        for (name, text) in [
            ("heart-soft", include_str!("../scenes/heart-soft.toml")),
            ("heart-sharp", include_str!("../scenes/heart-sharp.toml")),
            (
                "marschner-lobb",
                include_str!("../scenes/marschner-lobb.toml"),
            ),
            ("sphere-plane", include_str!("../scenes/sphere-plane.toml")),
            ("shell", include_str!("../scenes/shell.toml")),
            ("heart-lights", include_str!("../scenes/heart-lights.toml")),
        ] {
            let s = Scene::from_toml_str(text).unwrap_or_else(|e| panic!("{name}: {e}"));
            assert_eq!(
                Scene::from_toml_str(&s.to_toml_string()).unwrap(),
                s,
                "{name}"
            );
        }
    }

    #[test]
    fn presets_parse_by_name() {
        let s = Scene::from_toml_str(
            "method = \"pi-scs\"\nslice_distance = 2.0\n[transfer_function]\npreset = \"sharp\"\n",
        )
        .unwrap();
        assert_eq!(s.method, Method::PiScs);
        assert_eq!(
            s.transfer_function,
            TransferFunction::preset("sharp").unwrap()
        );
        for p in TransferFunction::PRESETS {
            TransferFunction::preset(p).unwrap().validate().unwrap();
        }
    }

    #[test]
    fn errors_name_field_and_range() {
        let e = Scene::from_toml_str("slice_distance = 20.0").unwrap_err();
        let msg = e.to_string();
        assert!(
            msg.contains("slice_distance") && msg.contains("[0.01, 8]"),
            "{msg}"
        );
        let e = Scene::from_toml_str("[viewport]\nwidth = 0\nheight = 4").unwrap_err();
        assert!(e.to_string().contains("viewport.width"), "{e}");
        let e = Scene::from_toml_str("[light]\ndirection = [0.0, 0.0, 0.0]").unwrap_err();
        assert!(e.to_string().contains("lights[0].direction"), "{e}");
        let e = Scene::from_toml_str("[transfer_function]\npreset = \"x\"").unwrap_err();
        assert!(e.to_string().contains("tissue"), "{e}");
        let e = "bogus".parse::<Method>().unwrap_err();
        assert!(e.to_string().contains("pi-scs"));
    }

    #[test]
    fn fidelities_read_and_write_by_name() {
        for f in Fidelity::ALL {
            assert_eq!(f.name().parse::<Fidelity>().unwrap(), f);
            assert_eq!(f.to_string(), f.name());
            let toml = format!("fidelity = \"{}\"", f.name());
            assert_eq!(Scene::from_toml_str(&toml).unwrap().fidelity, f);
        }
        assert!("Paper".parse::<Fidelity>().is_err());
    }

    #[test]
    fn methods_read_in_both_spellings() {
        for m in Method::ALL {
            let snake = m.name().replace('-', "_");
            assert_eq!(m.snake_name(), snake);
            for s in [m.name(), snake.as_str()] {
                assert_eq!(s.parse::<Method>().unwrap(), m, "{s}");
                let toml = format!("method = \"{s}\"");
                assert_eq!(Scene::from_toml_str(&toml).unwrap().method, m, "{s}");
            }
            // Written in the scene files' spelling.
            assert!(
                Scene {
                    method: m,
                    ..Scene::default()
                }
                .to_toml_string()
                .contains(&format!("method = \"{}\"", m.name()))
            );
        }
        for bad in ["pi-ICS", "raycast phong", "pi_scs_", ""] {
            assert!(bad.parse::<Method>().is_err(), "{bad}");
        }
    }

    #[test]
    fn no_light_table_means_none() {
        let s = Scene {
            lights: Vec::new(),
            ..Scene::default()
        };
        let back = Scene::from_toml_str(&s.to_toml_string()).unwrap();
        assert!(back.lights.is_empty());
        assert!(Scene::from_toml_str("").unwrap().lights.is_empty());
    }

    #[test]
    fn one_light_table_or_an_array_of_them() {
        // The `[light]` table of older files is one light.
        let old =
            Scene::from_toml_str("[light]\ndirection = [0.1, 0.2, 0.9]\nintensity = 0.5").unwrap();
        assert_eq!(old.lights.len(), 1);
        assert_eq!(old.lights[0].direction, [0.1, 0.2, 0.9]);
        assert_eq!(old.lights[0].intensity, 0.5);
        assert_eq!(old.lights[0].softness_deg, Light::default().softness_deg);
        let two = Scene::from_toml_str(
            "[[lights]]\ndirection = [0.1, 0.2, 0.9]\n[[lights]]\ndirection = [0.3, -0.2, -0.9]\ncolor = [0.5, 0.6, 1.0]\n",
        )
        .unwrap();
        assert_eq!(two.lights.len(), 2);
        assert_eq!(two.lights[1].color, [0.5, 0.6, 1.0]);
        // Written as `[[lights]]`, read back the same.
        let text = two.to_toml_string();
        assert!(text.contains("[[lights]]"), "{text}");
        assert_eq!(Scene::from_toml_str(&text).unwrap(), two);
        // Both spellings at once is ambiguous.
        assert!(
            Scene::from_toml_str("[light]\nintensity = 1.0\n[[lights]]\nintensity = 1.0\n")
                .is_err()
        );
        // A misspelt light field is an error, not ignored.
        let e = Scene::from_toml_str("[[lights]]\nintensty = 1.0\n").unwrap_err();
        assert!(e.to_string().contains("intensty"), "{e}");
    }

    #[test]
    fn light_count_and_light_fields_name_the_light() {
        let mut s = Scene {
            lights: vec![Light::default(); MAX_LIGHTS],
            ..Scene::default()
        };
        s.validate().unwrap();
        s.lights.push(Light::default());
        let e = s.validate().unwrap_err();
        assert_eq!(
            e,
            SceneError::Invalid {
                field: "lights".into(),
                message: format!("at most {MAX_LIGHTS} lights, got {}", MAX_LIGHTS + 1),
            }
        );
        s.lights.truncate(2);
        s.lights[1].direction = [0.0; 3];
        assert!(
            s.validate()
                .unwrap_err()
                .to_string()
                .contains("lights[1].direction")
        );
        s.lights[1] = Light {
            intensity: -1.0,
            ..Light::default()
        };
        assert!(
            s.validate()
                .unwrap_err()
                .to_string()
                .contains("lights[1].intensity")
        );
    }

    #[test]
    fn chromatic_extinction_is_read_checked_and_detected() {
        let s = Scene::from_toml_str(
            "[transfer_function]\npoints = [\n  { s = 0.0, color = [0.0, 0.0, 0.0], alpha = 0.0 },\n  { s = 1.0, color = [1.0, 1.0, 1.0], alpha = 0.5, extinction = [0.5, 1.0, 2.0] },\n]\n",
        )
        .unwrap();
        let tf = &s.transfer_function;
        assert!(tf.is_chromatic() && tf.has_light_extinction());
        assert_eq!(tf.eval_extinction(0.0), [1.0; 3]);
        assert_eq!(tf.eval_extinction(0.5), [0.75, 1.0, 1.5]);
        assert_eq!(Scene::from_toml_str(&s.to_toml_string()).unwrap(), s);
        let grey = TransferFunction::preset("tissue").unwrap();
        assert!(!grey.is_chromatic() && !grey.has_light_extinction());
        let skin = TransferFunction::preset("skin").unwrap();
        assert!(skin.is_chromatic());
        skin.validate().unwrap();
        // Scaled but the same in every channel: achromatic, yet not the eye's extinction.
        let mut half = grey.clone();
        half.points[2].extinction = Some([0.5; 3]);
        assert!(!half.is_chromatic() && half.has_light_extinction());
        for bad in [
            [-0.1, 1.0, 1.0],
            [1.0, f32::NAN, 1.0],
            [1.0, 1.0, MAX_EXTINCTION * 2.0],
        ] {
            let mut tf = grey.clone();
            tf.points[1].extinction = Some(bad);
            let e = tf.validate().unwrap_err().to_string();
            assert!(
                e.contains("transfer_function.points[1].extinction"),
                "{bad:?}: {e}"
            );
        }
    }

    #[test]
    fn tf_eval_steps_and_version() {
        let tf = TransferFunction {
            name: "custom".into(),
            points: vec![
                cp(0.0, [0.0; 3], 0.0),
                cp(0.5, [0.0; 3], 0.0),
                cp(0.5, [1.0; 3], 1.0),
                cp(1.0, [1.0; 3], 1.0),
            ],
        };
        assert_eq!(tf.eval(0.49).1, 0.0);
        assert_eq!(tf.eval(0.51).1, 1.0);
        assert_ne!(
            tf.version(),
            TransferFunction::constant([1.0; 3], 0.5).version()
        );
    }
}
