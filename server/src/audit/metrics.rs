//! The audit's families of `/metrics` (and the controller's error estimate they are compared
//! with), written into the exposition of [`crate::http::metrics`]. Every error is
//! [`renderer::metrics::ERROR_METRIC`] (`mad_covered` in the names).

use crate::http::metrics::Out;
use crate::stats::{ServerStatus, StreamStats};

pub(crate) fn render(o: &mut Out, status: &ServerStatus, streams: &[StreamStats]) {
    let n = |x: u64| Some(x as f64);
    o.per_stream(
        streams,
        "echo4d_estimated_error_mad_covered",
        "gauge",
        "Estimated error of the chosen settings (mean abs. difference over covered pixels to \
         the converged reference, 8-bit sRGB in [0, 1]): the frontier's times the audits' scale.",
        |s| s.render.estimated_error_mad_covered,
    );
    o.per_stream(
        streams,
        "echo4d_frontier_error_mad_covered",
        "gauge",
        "The frontier's (trade study's) error of the chosen settings.",
        |s| s.render.frontier_error_mad_covered,
    );
    o.per_stream(
        streams,
        "echo4d_error_scale",
        "gauge",
        "The audits' correction of the frontier's error for the chosen settings (1: none).",
        |s| s.render.error_scale,
    );
    o.per_stream(
        streams,
        "echo4d_audits_total",
        "counter",
        "Frames audited: their converged reference rendered and their error measured.",
        |s| n(s.audit.audited),
    );
    o.per_stream(
        streams,
        "echo4d_audits_exceeded_total",
        "counter",
        "Audits whose measured error exceeded the stream's minimum accuracy.",
        |s| n(s.audit.exceeded),
    );
    o.per_stream(
        streams,
        "echo4d_audits_abandoned_total",
        "counter",
        "Audits given up (too old, or the renderer refused the reference).",
        |s| n(s.audit.abandoned),
    );
    o.per_stream(
        streams,
        "echo4d_audit_seconds_total",
        "counter",
        "Render-thread seconds spent on the stream's audits.",
        |s| Some(s.audit.seconds),
    );
    o.per_stream(
        streams,
        "echo4d_audit_measured_error_mad_covered",
        "gauge",
        "Error the last audit measured (mean abs. difference over covered pixels).",
        |s| s.audit.last.as_ref().map(|a| a.measured_error_mad_covered),
    );
    o.per_stream(
        streams,
        "echo4d_audit_estimated_error_mad_covered",
        "gauge",
        "Error the last audited frame was published with.",
        |s| s.audit.last.as_ref().map(|a| a.estimated_error_mad_covered),
    );
    o.per_stream(
        streams,
        "echo4d_audit_error_ratio",
        "gauge",
        "Measured over estimated error of the last audit (above 1: the frame was worse than \
         it claimed).",
        |s| {
            s.audit
                .last
                .as_ref()
                .map(|a| a.ratio)
                .filter(|r| r.is_finite())
        },
    );
    let a = &status.audit;
    for (name, help, v) in [
        (
            "echo4d_audit_duty_cycle_limit",
            "Largest audit time as a fraction of render time (audit.duty_cycle; 0: off).",
            if a.enabled { a.duty_cycle } else { 0.0 },
        ),
        (
            "echo4d_audit_duty_cycle",
            "Audit time over render time so far, all streams.",
            a.measured_duty_cycle,
        ),
    ] {
        o.family(name, "gauge", help);
        o.sample(name, &[], v);
    }
    o.family(
        "echo4d_render_thread_audit_seconds_total",
        "counter",
        "Render-thread seconds spent on audits, all streams.",
    );
    o.sample("echo4d_render_thread_audit_seconds_total", &[], a.audit_s);
    o.family(
        "echo4d_render_thread_frame_seconds_total",
        "counter",
        "Render-thread seconds spent on frames, all streams.",
    );
    o.sample("echo4d_render_thread_frame_seconds_total", &[], a.render_s);
}
