//! Publish: the frame as subscribers receive it (encoded image + the numbers that go with it),
//! and the live frame's encoding: sRGB JPEG or PNG, by the renderer's `output` encoders (which
//! also write the linear EXR of snapshots and exports).
//!
//! Frames go out through a `tokio::sync::broadcast` of `Arc<PublishedFrame>`: a slow subscriber
//! lags and skips (its receiver reports how many), the render thread never waits for anyone.

use std::sync::Arc;

use bytes::Bytes;
use renderer::Frame;
use renderer::output::{self, OutputError};
use serde::{Deserialize, Serialize};

use crate::config::ImageFormat;
use crate::review::PublishedPlanes;
use crate::scene::Settings;

/// The numbers that travel with a published frame (the dashboard's per-frame JSON).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameMeta {
    pub stream: String,
    /// Frames rendered for this stream so far, this one included.
    pub frame: u64,
    /// Sequence number and acquisition time of the volume, from the sender.
    pub sequence: u64,
    pub timestamp_us: u64,
    pub width: u32,
    pub height: u32,
    pub format: ImageFormat,
    pub settings: Settings,
    pub predicted_s: f64,
    /// Render-thread time of the whole frame (upload, render, encode).
    pub frame_time_s: f64,
    pub upload_s: f64,
    pub render_s: f64,
    /// Slices the renderer processed (`renderer::FrameStats::slices`).
    #[serde(default)]
    pub slices: u32,
    /// Arrival of the volume to frame ready.
    pub latency_s: f64,
    pub deadline_s: f64,
    /// The controller's estimated error of the frame ([`renderer::metrics::ERROR_METRIC`]),
    /// calibrated by the stream's audits.
    pub error_mad_covered: f64,
    pub reason: String,
    /// Time of the frame's slice planes (resample, window, encode), part of `frame_time_s`;
    /// 0 when none were computed.
    #[serde(default)]
    pub planes_s: f64,
}

/// One frame for live subscribers.
#[derive(Debug, Clone, PartialEq)]
pub struct PublishedFrame {
    pub meta: FrameMeta,
    /// JPEG or PNG bytes (sRGB), per `meta.format`.
    pub image: Bytes,
    /// The frame's slice planes, when someone wanted them (`crate::review`).
    pub planes: Option<Arc<PublishedPlanes>>,
}

/// Encodes a rendered frame as sRGB PNG or JPEG (the renderer's encoders: alpha dropped, the
/// background is composited).
pub fn encode(
    frame: &Frame,
    format: ImageFormat,
    jpeg_quality: u8,
) -> Result<Vec<u8>, OutputError> {
    Ok(match format {
        ImageFormat::Png => output::encode_png(frame)?,
        ImageFormat::Jpeg => output::encode_jpeg(frame, jpeg_quality)?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn encodings_decode_back() {
        let (width, height) = (5u32, 3u32);
        let rgba: Vec<f32> = (0..width * height)
            .flat_map(|i| [i as f32 / 15.0, 0.5, 0.0, 1.0])
            .collect();
        let frame = Frame {
            width,
            height,
            rgba,
            stats: renderer::FrameStats::default(),
        };
        let png = encode(&frame, ImageFormat::Png, 90).unwrap();
        let img = image::load_from_memory(&png).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), (5, 3));
        assert_eq!(img.get_pixel(0, 0).0, [0, 188, 0]);
        let jpg = encode(&frame, ImageFormat::Jpeg, 90).unwrap();
        assert_eq!(&jpg[..2], &[0xFF, 0xD8]);
        let short = Frame {
            rgba: frame.rgba[..8].to_vec(),
            ..frame
        };
        assert!(encode(&short, ImageFormat::Png, 90).is_err());
    }
}
