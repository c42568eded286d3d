//! `/metrics`: the server's numbers in the Prometheus text exposition format (version 0.0.4).
//!
//! Hand-written (a few dozen lines) rather than a metrics registry: every number already lives
//! in [`StreamStats`] / [`ServerStatus`], so the exposition is a pure function of a snapshot.
//! One `# HELP` / `# TYPE` pair per family, then one sample per stream (label `stream`).

use std::fmt::Write;

use super::state::HttpStatus;
use crate::budget::MemoryStatus;
use crate::stats::{Percentiles, ServerStatus, StreamStats};

pub const CONTENT_TYPE: &str = "text/plain; version=0.0.4; charset=utf-8";

/// Escapes a label value (backslash, double quote, newline), as the format requires.
pub fn escape_label(v: &str) -> String {
    let mut s = String::with_capacity(v.len());
    for c in v.chars() {
        match c {
            '\\' => s.push_str("\\\\"),
            '"' => s.push_str("\\\""),
            '\n' => s.push_str("\\n"),
            c => s.push(c),
        }
    }
    s
}

/// A sample value as the format spells it (`NaN`, `+Inf`, `-Inf`).
pub fn format_value(v: f64) -> String {
    if v.is_nan() {
        "NaN".into()
    } else if v == f64::INFINITY {
        "+Inf".into()
    } else if v == f64::NEG_INFINITY {
        "-Inf".into()
    } else {
        format!("{v}")
    }
}

#[derive(Debug, Default)]
pub(crate) struct Out {
    text: String,
}

impl Out {
    pub(crate) fn family(&mut self, name: &str, kind: &str, help: &str) {
        let _ = writeln!(self.text, "# HELP {name} {help}");
        let _ = writeln!(self.text, "# TYPE {name} {kind}");
    }

    pub(crate) fn sample(&mut self, name: &str, labels: &[(&str, &str)], v: f64) {
        self.text.push_str(name);
        if !labels.is_empty() {
            self.text.push('{');
            for (i, (k, val)) in labels.iter().enumerate() {
                if i > 0 {
                    self.text.push(',');
                }
                let _ = write!(self.text, "{k}=\"{}\"", escape_label(val));
            }
            self.text.push('}');
        }
        let _ = writeln!(self.text, " {}", format_value(v));
    }

    /// A family with one unlabelled sample.
    pub(crate) fn single(&mut self, name: &str, kind: &str, help: &str, v: f64) {
        self.family(name, kind, help);
        self.sample(name, &[], v);
    }

    /// A family with one sample per stream.
    pub(crate) fn per_stream(
        &mut self,
        streams: &[StreamStats],
        name: &str,
        kind: &str,
        help: &str,
        f: impl Fn(&StreamStats) -> Option<f64>,
    ) {
        self.family(name, kind, help);
        for s in streams {
            if let Some(v) = f(s) {
                self.sample(name, &[("stream", &s.stream)], v);
            }
        }
    }

    fn quantiles(
        &mut self,
        streams: &[StreamStats],
        name: &str,
        help: &str,
        f: impl Fn(&StreamStats) -> Percentiles,
    ) {
        self.family(name, "gauge", help);
        for s in streams {
            let p = f(s);
            if p.count == 0 {
                continue;
            }
            for (q, v) in [
                ("0.5", p.p50),
                ("0.95", p.p95),
                ("0.99", p.p99),
                ("1", p.max),
            ] {
                self.sample(name, &[("stream", &s.stream), ("quantile", q)], v);
            }
        }
    }
}

/// The memory budget's families.
fn memory(o: &mut Out, m: &MemoryStatus) {
    o.single(
        "echo4d_memory_budget_bytes",
        "gauge",
        "The memory budget over message bodies being received and volumes held.",
        m.budget_bytes as f64,
    );
    o.family(
        "echo4d_memory_used_bytes",
        "gauge",
        "Memory the budget grants now, by use (receiving: message buffers; volumes: decoded \
         volumes waiting, rendering or queued for the recorder; review: volumes and images the \
         cine rings keep).",
    );
    for (what, v) in [
        ("receiving", m.receiving_bytes),
        ("volumes", m.volumes_bytes),
        ("review", m.review_bytes),
    ] {
        o.sample("echo4d_memory_used_bytes", &[("use", what)], v as f64);
    }
    o.single(
        "echo4d_memory_peak_bytes",
        "gauge",
        "The most the memory budget granted at once.",
        m.peak_bytes as f64,
    );
    o.single(
        "echo4d_memory_waits_total",
        "counter",
        "Requests for memory that had to wait for other messages or volumes to release theirs.",
        m.waits_total as f64,
    );
    o.single(
        "echo4d_memory_wait_seconds_total",
        "counter",
        "Seconds spent waiting for memory, all requests.",
        m.waited_seconds_total,
    );
    o.family(
        "echo4d_memory_refused_total",
        "counter",
        "Requests for memory refused (the message dropped unbuffered, or the copy not made), by \
         reason.",
    );
    for (reason, v) in &m.refused_total {
        o.sample(
            "echo4d_memory_refused_total",
            &[("reason", reason)],
            *v as f64,
        );
    }
}

/// The whole exposition.
pub fn render(status: &ServerStatus, streams: &[StreamStats], http: &HttpStatus) -> String {
    let mut o = Out::default();
    let n = |x: u64| Some(x as f64);

    o.family(
        "echo4d_build_info",
        "gauge",
        "Server version and renderer backend (value 1).",
    );
    o.sample(
        "echo4d_build_info",
        &[("version", &status.version), ("backend", &status.backend)],
        1.0,
    );
    o.single(
        "echo4d_uptime_seconds",
        "gauge",
        "Seconds since the server started.",
        status.uptime_s,
    );
    o.single(
        "echo4d_connections_open",
        "gauge",
        "Ingest connections open now.",
        status.connections_open as f64,
    );
    o.single(
        "echo4d_connections_total",
        "counter",
        "Ingest connections accepted.",
        status.connections_total as f64,
    );
    o.single(
        "echo4d_connections_refused_total",
        "counter",
        "Ingest connections refused at the connection limit.",
        status.connections_refused as f64,
    );
    o.family(
        "echo4d_connections_closed_total",
        "counter",
        "Ingest connections closed or refused, by reason.",
    );
    for (reason, v) in status.connections_closed.by_reason() {
        o.sample(
            "echo4d_connections_closed_total",
            &[("reason", reason)],
            v as f64,
        );
    }
    o.single(
        "echo4d_connection_task_panics_total",
        "counter",
        "Connection tasks that panicked (a bug; each is logged).",
        status.connection_task_panics as f64,
    );
    o.single(
        "echo4d_streams",
        "gauge",
        "Streams known to the server.",
        status.streams as f64,
    );
    o.single(
        "echo4d_frames_published_total",
        "counter",
        "Frames rendered and published, all streams.",
        status.frames_published as f64,
    );
    o.family(
        "echo4d_unattributed_rejects_total",
        "counter",
        "Messages rejected before a stream was known, by reason.",
    );
    for (reason, v) in &status.unattributed_rejects {
        o.sample(
            "echo4d_unattributed_rejects_total",
            &[("reason", reason)],
            *v as f64,
        );
    }
    memory(&mut o, &status.memory);

    o.per_stream(
        streams,
        "echo4d_volumes_received_total",
        "counter",
        "Volumes received (= rendered + skipped stale + rejected + pending + in flight).",
        |s| n(s.received),
    );
    o.per_stream(
        streams,
        "echo4d_volumes_rendered_total",
        "counter",
        "Volumes rendered.",
        |s| n(s.rendered),
    );
    o.per_stream(
        streams,
        "echo4d_volumes_skipped_stale_total",
        "counter",
        "Volumes replaced by a newer one before they were rendered (latest wins).",
        |s| n(s.skipped_stale),
    );
    o.family(
        "echo4d_volumes_rejected_total",
        "counter",
        "Volumes rejected, by reason.",
    );
    for s in streams {
        for (reason, v) in &s.rejected_by_reason {
            o.sample(
                "echo4d_volumes_rejected_total",
                &[("stream", &s.stream), ("reason", reason)],
                *v as f64,
            );
        }
    }
    o.per_stream(
        streams,
        "echo4d_volumes_pending",
        "gauge",
        "1 when a volume waits in the stream's latest-wins slot.",
        |s| n(s.pending),
    );
    o.per_stream(
        streams,
        "echo4d_volumes_in_flight",
        "gauge",
        "1 while the render thread renders a volume of the stream.",
        |s| n(s.in_flight),
    );
    o.per_stream(
        streams,
        "echo4d_received_bytes_total",
        "counter",
        "Voxel payload bytes received.",
        |s| n(s.bytes),
    );
    o.per_stream(
        streams,
        "echo4d_non_finite_voxels_total",
        "counter",
        "Non-finite float voxels replaced by 0 at ingest.",
        |s| n(s.non_finite_voxels),
    );
    o.per_stream(
        streams,
        "echo4d_volumes_per_second",
        "gauge",
        "Arrival rate (EWMA of the inter-arrival time).",
        |s| Some(s.volumes_per_s),
    );
    o.per_stream(
        streams,
        "echo4d_data_rate_bytes_per_second",
        "gauge",
        "Arrival data rate.",
        |s| Some(s.mb_per_s * 1e6),
    );
    o.per_stream(
        streams,
        "echo4d_inter_arrival_seconds",
        "gauge",
        "EWMA of the time between volumes.",
        |s| s.inter_arrival_s,
    );
    o.per_stream(
        streams,
        "echo4d_jitter_seconds",
        "gauge",
        "EWMA of the inter-arrival deviation.",
        |s| Some(s.jitter_s),
    );
    o.per_stream(
        streams,
        "echo4d_deadline_seconds",
        "gauge",
        "Current deadline D = min(inter-arrival period, latency budget).",
        |s| Some(s.deadline_s),
    );
    o.per_stream(
        streams,
        "echo4d_latency_budget_seconds",
        "gauge",
        "The stream's latency budget.",
        |s| Some(s.scene.latency_budget_s),
    );
    o.per_stream(
        streams,
        "echo4d_deadline_misses_total",
        "counter",
        "Frames whose frame time exceeded the deadline.",
        |s| n(s.render.deadline_misses),
    );
    o.quantiles(
        streams,
        "echo4d_frame_time_seconds",
        "Render-thread time per frame over the statistics window (quantile 1 = max).",
        |s| s.render.frame_time_s,
    );
    o.quantiles(
        streams,
        "echo4d_latency_seconds",
        "Arrival to frame ready over the statistics window (quantile 1 = max).",
        |s| s.render.latency_s,
    );
    o.per_stream(
        streams,
        "echo4d_slice_distance_voxels",
        "gauge",
        "Slice distance d chosen for the last frame.",
        |s| s.render.current.map(|c| f64::from(c.slice_distance)),
    );
    o.per_stream(
        streams,
        "echo4d_subsamples",
        "gauge",
        "SCS sub-samples n chosen for the last frame.",
        |s| s.render.current.map(|c| f64::from(c.subsamples)),
    );
    o.family(
        "echo4d_method",
        "gauge",
        "Method of the last frame (value 1 on its label).",
    );
    for s in streams {
        if let Some(c) = s.render.current {
            o.sample(
                "echo4d_method",
                &[("stream", &s.stream), ("method", c.method.snake_name())],
                1.0,
            );
        }
    }
    o.per_stream(
        streams,
        "echo4d_predicted_frame_seconds",
        "gauge",
        "The controller's predicted frame time for the last frame.",
        |s| s.render.predicted_s,
    );
    o.per_stream(
        streams,
        "echo4d_measured_frame_seconds",
        "gauge",
        "The measured frame time of the last frame.",
        |s| s.render.measured_s,
    );
    crate::audit::metrics::render(&mut o, status, streams);
    o.per_stream(
        streams,
        "echo4d_settings_changes_total",
        "counter",
        "Times the controller changed the settings.",
        |s| n(s.render.settings_changes),
    );
    o.per_stream(
        streams,
        "echo4d_volumes_recorded_total",
        "counter",
        "Volumes written to the recording.",
        |s| n(s.recording.recorded),
    );
    o.per_stream(
        streams,
        "echo4d_volumes_not_recorded_total",
        "counter",
        "Volumes the recorder did not write (queue full, volume bound reached, or stopped).",
        |s| n(s.recording.record_dropped),
    );
    o.per_stream(
        streams,
        "echo4d_record_write_errors_total",
        "counter",
        "Recorder write errors (a full disk, a failing folder); the first stops the recording.",
        |s| n(s.recording.record_errors),
    );

    let h = http;
    for (name, kind, help, v) in [
        (
            "echo4d_http_ws_clients",
            "gauge",
            "Dashboard WebSocket clients connected.",
            h.ws_clients as u64,
        ),
        (
            "echo4d_http_ws_connections_total",
            "counter",
            "Dashboard WebSocket connections accepted.",
            h.ws_connections_total,
        ),
        (
            "echo4d_http_ws_refused_total",
            "counter",
            "WebSocket upgrades refused at the client limit.",
            h.ws_refused_total,
        ),
        (
            "echo4d_http_ws_frames_sent_total",
            "counter",
            "Frames sent to WebSocket clients.",
            h.ws_frames_sent_total,
        ),
        (
            "echo4d_http_ws_frames_skipped_total",
            "counter",
            "Frames WebSocket clients skipped because they lagged.",
            h.ws_frames_skipped_total,
        ),
        (
            "echo4d_http_ws_send_timeouts_total",
            "counter",
            "WebSocket clients dropped for a send timeout.",
            h.ws_send_timeouts_total,
        ),
        (
            "echo4d_http_unauthorized_total",
            "counter",
            "Write requests refused for a missing or wrong token.",
            h.unauthorized_total,
        ),
        (
            "echo4d_http_scene_updates_total",
            "counter",
            "Scene updates applied.",
            h.scene_updates_total,
        ),
        (
            "echo4d_http_scene_updates_refused_total",
            "counter",
            "Scene updates refused (bad input).",
            h.scene_updates_refused_total,
        ),
        (
            "echo4d_http_origin_refused_total",
            "counter",
            "State changes and WebSocket upgrades refused for a foreign Origin.",
            h.origin_refused_total,
        ),
        (
            "echo4d_http_tls",
            "gauge",
            "1 when the dashboard is served over HTTPS.",
            u64::from(h.tls),
        ),
        (
            "echo4d_http_tls_handshakes_total",
            "counter",
            "TLS handshakes completed.",
            h.tls_handshakes_total,
        ),
        (
            "echo4d_http_tls_handshake_failures_total",
            "counter",
            "TLS handshakes that failed or timed out.",
            h.tls_handshake_failures_total,
        ),
        (
            "echo4d_http_tls_reloads_total",
            "counter",
            "Certificate reloads (SIGHUP or changed files).",
            h.tls_reloads_total,
        ),
        (
            "echo4d_http_tls_reload_failures_total",
            "counter",
            "Certificate reloads that failed (the previous certificate stayed in use).",
            h.tls_reload_failures_total,
        ),
    ] {
        o.family(name, kind, help);
        o.sample(name, &[], v as f64);
    }
    o.text
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn escaping_and_values() {
        assert_eq!(escape_label("a\"b\\c\nd"), "a\\\"b\\\\c\\nd");
        assert_eq!(format_value(f64::NAN), "NaN");
        assert_eq!(format_value(f64::INFINITY), "+Inf");
        assert_eq!(format_value(-f64::INFINITY), "-Inf");
        assert_eq!(format_value(2.5), "2.5");
        assert_eq!(format_value(3.0), "3");
    }
}
