//! The controller's correction of the frontier's error from the audits.
//!
//! The frontier's error was measured offline (other volumes, other views, another viewport); the
//! audit measures the error of frames this stream really showed. Each stream's controller keeps
//! a [`Calibration`]: for each setting it has audited, the last measured ratio
//! `measured / frontier error` (an EWMA in log space), and a stream-wide ratio for the settings
//! it has not audited yet. The controller's estimate of a point is its frontier error times
//! that ratio ([`Calibration::scale`]); the minimum accuracy bounds the estimate, so a setting
//! whose audit measured more than the bound is left for a finer one.
//!
//! Bounds and decay: every ratio is clamped to `[1 / max_error_scale, max_error_scale]`; when
//! the picture changes (scene preset, transfer function, light, camera, viewport, crop, volume
//! size: [`picture_key`]) the per-setting ratios are dropped (they measured another picture) and
//! the stream-wide ratio decays towards 1 by `scene_change_decay` in log space. An audit of a
//! frame whose picture is no longer the stream's is reported but not applied.

use serde::{Deserialize, Serialize};

use crate::config::in_range;
use crate::frontier::FrontierPoint;
use crate::scene::Settings;

/// Smallest frontier error a ratio is taken against: a frontier point of error 0 (the study's
/// own reference) must not turn one audit into an infinite scale.
pub const ERROR_FLOOR: f64 = 1e-4;

/// Tuning of the calibration (`[controller.calibration]` in the config file).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CalibrationConfig {
    /// Largest correction of the frontier's error either way: ratios are clamped to
    /// `[1 / max_error_scale, max_error_scale]` (1–100).
    pub max_error_scale: f64,
    /// Weight of a new audit in a ratio already measured (EWMA in log space, (0, 1]); the first
    /// audit of a setting sets its ratio.
    pub audit_weight: f64,
    /// On a change of the picture, the stream-wide log ratio is multiplied by this ([0, 1]):
    /// 0 forgets it, 1 keeps it.
    pub scene_change_decay: f64,
}

impl Default for CalibrationConfig {
    fn default() -> Self {
        CalibrationConfig {
            max_error_scale: 8.0,
            audit_weight: 0.5,
            scene_change_decay: 0.5,
        }
    }
}

impl CalibrationConfig {
    /// Range checks, naming the config key.
    pub fn validate(&self) -> Result<(), String> {
        in_range(
            "controller.calibration.max_error_scale",
            self.max_error_scale,
            1.0,
            100.0,
        )?;
        if !(self.audit_weight > 0.0 && self.audit_weight <= 1.0) {
            return Err(format!(
                "controller.calibration.audit_weight = {} must be in (0, 1]",
                self.audit_weight
            ));
        }
        in_range(
            "controller.calibration.scene_change_decay",
            self.scene_change_decay,
            0.0,
            1.0,
        )
    }
}

/// What an audit measured, as the calibration takes it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AuditOutcome {
    /// The decision frame of the audited frame.
    pub frame: u64,
    pub settings: Settings,
    /// The frontier's error of the audited settings.
    pub frontier_error: f64,
    /// The error the audit measured.
    pub measured_error: f64,
    /// [`picture_key`] of the audited frame.
    pub picture: u64,
}

/// What applying an audit did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Applied {
    /// The ratio of the audited setting (and the stream-wide one) moved to `scale`.
    Calibrated { scale: f64 },
    /// The audited frame showed another picture than the stream does now: not applied.
    Stale,
}

/// One stream's correction of the frontier's error.
#[derive(Debug, Clone, PartialEq)]
pub struct Calibration {
    cfg: CalibrationConfig,
    /// ln of the stream-wide ratio.
    log_scale: f64,
    /// ln of the ratio of each audited setting of the current picture.
    audited: Vec<(Settings, f64)>,
    picture: Option<u64>,
}

impl Calibration {
    pub fn new(cfg: CalibrationConfig) -> Self {
        Calibration {
            cfg,
            log_scale: 0.0,
            audited: Vec::new(),
            picture: None,
        }
    }

    fn clamp(&self, log_ratio: f64) -> f64 {
        let max = self.cfg.max_error_scale.max(1.0).ln();
        log_ratio.clamp(-max, max)
    }

    /// The factor on the frontier's error of `settings`: its own audited ratio, else the
    /// stream-wide one.
    pub fn scale(&self, settings: &Settings) -> f64 {
        self.audited
            .iter()
            .find(|(s, _)| s == settings)
            .map_or(self.log_scale, |(_, l)| *l)
            .exp()
    }

    /// The stream-wide factor (for the settings not audited yet).
    pub fn stream_scale(&self) -> f64 {
        self.log_scale.exp()
    }

    /// The calibrated error estimate of a frontier point.
    pub fn estimate(&self, p: &FrontierPoint) -> f64 {
        p.error_mad_covered * self.scale(&p.settings())
    }

    /// Whether `settings` has its own audited ratio for the current picture.
    pub fn is_audited(&self, settings: &Settings) -> bool {
        self.audited.iter().any(|(s, _)| s == settings)
    }

    /// The stream now shows `picture`; `true` when that is a change (the per-setting ratios are
    /// dropped and the stream-wide one decays).
    pub fn picture(&mut self, picture: u64) -> bool {
        match self.picture {
            Some(p) if p == picture => false,
            None => {
                self.picture = Some(picture);
                false
            }
            Some(_) => {
                self.picture = Some(picture);
                self.audited.clear();
                self.log_scale *= self.cfg.scene_change_decay.clamp(0.0, 1.0);
                true
            }
        }
    }

    /// Takes an audit into the ratios, unless it audited another picture.
    pub fn apply(&mut self, a: &AuditOutcome) -> Applied {
        if self.picture.is_some_and(|p| p != a.picture) {
            return Applied::Stale;
        }
        self.picture = Some(a.picture);
        let ratio = a.measured_error.max(0.0) / a.frontier_error.max(ERROR_FLOOR);
        // A measured error of 0 (a frame equal to its reference) is the smallest ratio allowed.
        let log_ratio = self.clamp(if ratio > 0.0 { ratio.ln() } else { f64::MIN });
        let w = self.cfg.audit_weight.clamp(f64::MIN_POSITIVE, 1.0);
        match self.audited.iter_mut().find(|(s, _)| *s == a.settings) {
            Some((_, l)) => *l += w * (log_ratio - *l),
            None => self.audited.push((a.settings, log_ratio)),
        }
        self.log_scale = self.clamp(self.log_scale + w * (log_ratio - self.log_scale));
        Applied::Calibrated {
            scale: self.scale(&a.settings),
        }
    }
}

/// A key of everything about a frame's picture but the controller's settings: two frames with
/// the same key differ only in method, `d` and `n`. `scene` is the renderer scene of the frame
/// (its method, `d`, `n` and fidelity are ignored), `dims` the volume's size.
pub fn picture_key(scene: &renderer::Scene, dims: [u32; 3]) -> u64 {
    use std::hash::{Hash, Hasher};
    let neutral = renderer::Scene {
        method: renderer::Method::Ics,
        slice_distance: 1.0,
        subsamples: 0,
        fidelity: renderer::Fidelity::Default,
        ..scene.clone()
    };
    // The scene's own serialisation names every field it has (and any it gains).
    let text = serde_json::to_string(&neutral).unwrap_or_default();
    let mut h = std::collections::hash_map::DefaultHasher::new();
    text.hash(&mut h);
    dims.hash(&mut h);
    h.finish()
}

#[cfg(test)]
mod tests {
    use super::*;
    use renderer::Method;

    fn point(d: f32, e: f64) -> FrontierPoint {
        FrontierPoint {
            method: Method::Ics,
            slice_distance: d,
            subsamples: 0,
            relative_cost: 1.0 / f64::from(d),
            error_mad_covered: e,
        }
    }

    fn audit(p: &FrontierPoint, measured: f64, picture: u64) -> AuditOutcome {
        AuditOutcome {
            frame: 1,
            settings: p.settings(),
            frontier_error: p.error_mad_covered,
            measured_error: measured,
            picture,
        }
    }

    #[test]
    fn an_audited_setting_takes_its_measured_error_and_others_the_stream_ratio() {
        let mut c = Calibration::new(CalibrationConfig::default());
        let (coarse, fine) = (point(4.0, 0.02), point(1.0, 0.005));
        c.picture(7);
        assert_eq!(c.estimate(&coarse), 0.02);
        assert_eq!(
            c.apply(&audit(&coarse, 0.05, 7)),
            Applied::Calibrated { scale: 2.5 }
        );
        // The audited setting: exactly what was measured.
        assert!((c.estimate(&coarse) - 0.05).abs() < 1e-12);
        assert!(c.is_audited(&coarse.settings()));
        // Another setting: the stream-wide ratio, moved half way (in log space) towards 2.5.
        assert!((c.stream_scale() - 2.5f64.sqrt()).abs() < 1e-12);
        assert!((c.estimate(&fine) - 0.005 * 2.5f64.sqrt()).abs() < 1e-12);
        // A second audit of the same setting moves its ratio half way.
        c.apply(&audit(&coarse, 0.02, 7));
        assert!((c.scale(&coarse.settings()) - 2.5f64.sqrt()).abs() < 1e-12);
    }

    #[test]
    fn ratios_are_bounded_and_a_zero_error_is_no_infinity() {
        let mut c = Calibration::new(CalibrationConfig::default());
        let p = point(2.0, 0.01);
        c.apply(&audit(&p, 10.0, 1));
        assert!((c.scale(&p.settings()) - 8.0).abs() < 1e-9);
        c.apply(&audit(&p, 0.0, 1));
        c.apply(&audit(&p, 0.0, 1));
        assert!(c.scale(&p.settings()) >= 1.0 / 8.0 - 1e-12);
        // A frontier error of 0 is taken as the floor.
        let z = point(0.5, 0.0);
        c.apply(&audit(&z, 0.0004, 1));
        assert!((c.scale(&z.settings()) - 4.0).abs() < 1e-9);
        for v in [f64::NAN, f64::INFINITY, -1.0] {
            c.apply(&audit(&p, v, 1));
            let s = c.scale(&p.settings());
            assert!(s.is_finite() && (1.0 / 8.0..=8.0).contains(&s), "{v}: {s}");
        }
    }

    #[test]
    fn a_new_picture_drops_what_was_audited_and_decays_the_rest() {
        let mut c = Calibration::new(CalibrationConfig::default());
        let p = point(2.0, 0.01);
        assert!(!c.picture(1));
        c.apply(&audit(&p, 0.04, 1));
        let before = c.stream_scale().ln();
        assert!(!c.picture(1), "the same picture is no change");
        assert!(c.picture(2));
        assert!(!c.is_audited(&p.settings()));
        assert!((c.stream_scale().ln() - 0.5 * before).abs() < 1e-12);
        // An audit of the old picture finishing now is not applied.
        assert_eq!(c.apply(&audit(&p, 0.5, 1)), Applied::Stale);
        assert!(!c.is_audited(&p.settings()));
        // Many changes (a camera being dragged) bring the estimate back to the frontier's.
        for k in 3..40 {
            c.picture(k);
        }
        assert!((c.stream_scale() - 1.0).abs() < 1e-6);
    }

    #[test]
    fn the_picture_key_ignores_the_settings_and_sees_the_rest() {
        let base = renderer::Scene::builtin("heart").unwrap();
        let dims = [32, 32, 32];
        let k = picture_key(&base, dims);
        let mut other_settings = base.clone();
        other_settings.method = Method::PiScs;
        other_settings.slice_distance = 3.0;
        other_settings.subsamples = 2;
        assert_eq!(picture_key(&other_settings, dims), k);
        let mut cam = base.clone();
        cam.camera.azimuth_deg += 1.0;
        assert_ne!(picture_key(&cam, dims), k);
        let mut light = base.clone();
        if let Some(l) = light.lights.first_mut() {
            l.direction[0] += 0.1;
        }
        assert_ne!(picture_key(&light, dims), k);
        assert_ne!(picture_key(&base, [32, 32, 33]), k);
    }

    #[test]
    fn config_ranges() {
        CalibrationConfig::default().validate().unwrap();
        let bad: [fn(&mut CalibrationConfig); 3] = [
            |c| c.max_error_scale = 0.5,
            |c| c.audit_weight = 0.0,
            |c| c.scene_change_decay = 1.5,
        ];
        for set in bad {
            let mut bad = CalibrationConfig::default();
            set(&mut bad);
            assert!(bad.validate().is_err(), "{bad:?}");
        }
    }
}
