//! The JSON bodies the REST API and the WebSocket feed share: the stream query, the status
//! and the control options.

use renderer::Method;
use renderer::scene::{
    MAX_AZIMUTH_DEG, MAX_ELEVATION_DEG, MAX_EXTINCTION, MAX_LIGHTS, MAX_VIEWPORT,
};
use serde::{Deserialize, Serialize};

use super::state::{AppState, HttpStatus};
use crate::scene::{MAX_ERROR_MAD_COVERED, MAX_LATENCY_BUDGET_S};
use crate::stats::ServerStatus;

/// `?stream=NAME`; absent means the first stream.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StreamQuery {
    pub stream: Option<String>,
}

/// `GET /api/status`: the server's status with the HTTP side's counters.
#[derive(Debug, Serialize)]
pub struct StatusBody {
    #[serde(flatten)]
    pub server: ServerStatus,
    pub http: HttpStatus,
}

pub fn status_body(state: &AppState) -> StatusBody {
    StatusBody {
        server: state.handle.status(),
        http: state.http_status(),
    }
}

/// What a scene preset brings for the fields a stream leaves unset (`null` in its scene).
#[derive(Debug, Clone, Serialize)]
pub struct PresetDefaults {
    pub transfer_function: String,
    /// `null`: the preset renders without a light (ambient only).
    pub light_dir: Option<[f32; 3]>,
    /// Every light of the preset (`light_dir` is the first one's direction).
    pub lights: Vec<renderer::Light>,
    pub camera_azimuth_deg: f32,
    pub camera_elevation_deg: f32,
}

/// `GET /api/options`: what the controls may be set to.
#[derive(Debug, Serialize)]
pub struct Options {
    /// Scene presets (`renderer::Scene::builtin`).
    pub presets: Vec<&'static str>,
    /// Transfer-function presets (`renderer::TransferFunction::preset`).
    pub transfer_functions: Vec<&'static str>,
    pub preset_defaults: std::collections::BTreeMap<&'static str, PresetDefaults>,
    /// Method names as the API spells them (`pi_ics`).
    pub methods: Vec<String>,
    pub max_latency_budget_s: f64,
    pub max_viewport_side: u32,
    pub max_camera_elevation_deg: f32,
    pub max_camera_azimuth_deg: f32,
    /// Largest `max_error_mad_covered` accepted.
    pub max_error_mad_covered: f64,
    /// The error measure of every error the API reports ([`renderer::metrics::ERROR_METRIC`]).
    pub error_metric: &'static str,
    /// Most lights a scene may have (`lights`).
    pub max_lights: usize,
    /// Largest per-channel light extinction (`extinction`), relative to the opacity's.
    pub max_extinction: f32,
    pub body_limit_bytes: usize,
    pub token_required: bool,
}

pub fn options_value(state: &AppState) -> Options {
    Options {
        presets: renderer::Scene::BUILTINS.to_vec(),
        transfer_functions: renderer::TransferFunction::PRESETS.to_vec(),
        preset_defaults: renderer::Scene::BUILTINS
            .iter()
            .filter_map(|&name| {
                let s = renderer::Scene::builtin(name)?;
                Some((
                    name,
                    PresetDefaults {
                        transfer_function: s.transfer_function.name.clone(),
                        light_dir: s.lights.first().map(|l| l.direction),
                        lights: s.lights.clone(),
                        camera_azimuth_deg: s.camera.azimuth_deg,
                        camera_elevation_deg: s.camera.elevation_deg,
                    },
                ))
            })
            .collect(),
        methods: Method::ALL
            .into_iter()
            .map(|m| m.snake_name().to_owned())
            .collect(),
        max_latency_budget_s: MAX_LATENCY_BUDGET_S,
        max_viewport_side: MAX_VIEWPORT,
        max_camera_elevation_deg: MAX_ELEVATION_DEG,
        max_camera_azimuth_deg: MAX_AZIMUTH_DEG,
        max_error_mad_covered: MAX_ERROR_MAD_COVERED,
        error_metric: renderer::metrics::ERROR_METRIC,
        max_lights: MAX_LIGHTS,
        max_extinction: MAX_EXTINCTION,
        body_limit_bytes: state.cfg.body_limit_bytes,
        token_required: state.cfg.token.is_some(),
    }
}
