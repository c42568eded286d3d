//! Exports of the review: one frame as PNG (sRGB) or EXR (linear f32), the ring as a 3D Slicer
//! sequence of its volumes (`.seq.nrrd`, through `protocol::file`) or as a tar of PNGs with an
//! `index.json` of their times and settings.

use std::sync::Arc;

use protocol::Volume;
use protocol::file::{self, FileFormat, WriteOptions};
use serde::Serialize;

use super::{CineFrame, Refined, ReviewError};
use crate::config::ImageFormat;
use crate::publish;
use crate::scene::Settings;
use renderer::output::OutputError;

/// The frame as an sRGB PNG: the refined image when there is one, else from the linear image
/// while it is held, else the published image (decoded when it was a JPEG).
pub fn frame_png(f: &CineFrame, refined: Option<&Refined>) -> Result<Vec<u8>, ReviewError> {
    let enc = |e: OutputError| ReviewError::Encode(e.to_string());
    if let Some(r) = refined {
        return Ok(r.png.to_vec());
    }
    if let Some(h) = &f.held {
        return publish::encode(&h.rendered, ImageFormat::Png, 100).map_err(enc);
    }
    match f.published.meta.format {
        ImageFormat::Png => Ok(f.published.image.to_vec()),
        ImageFormat::Jpeg => {
            let img = image::load_from_memory(&f.published.image)
                .map_err(|e| ReviewError::Encode(e.to_string()))?
                .to_rgb8();
            let mut out = std::io::Cursor::new(Vec::new());
            img.write_to(&mut out, image::ImageFormat::Png)
                .map_err(|e| ReviewError::Encode(e.to_string()))?;
            Ok(out.into_inner())
        }
    }
}

/// The frame as a linear f32 RGBA OpenEXR: the refined image, or the frame's own while held.
pub fn frame_exr(f: &CineFrame, refined: Option<&Refined>) -> Result<Vec<u8>, ReviewError> {
    let rendered = match (refined, &f.held) {
        (Some(r), _) => &r.rendered,
        (None, Some(h)) => &h.rendered,
        (None, None) => {
            return Err(ReviewError::Gone(format!(
                "frame {} no longer holds its linear image (dropped for memory): export it as PNG",
                f.frame()
            )));
        }
    };
    renderer::output::encode_exr(rendered).map_err(|e| ReviewError::Encode(e.to_string()))
}

/// The frames' volumes as one `.seq.nrrd` (their acquisition times on the list axis). Every
/// frame must still hold its volume, and all must share one grid.
pub fn sequence(frames: &[CineFrame], first_index: usize) -> Result<Vec<u8>, ReviewError> {
    let missing: Vec<usize> = frames
        .iter()
        .enumerate()
        .filter(|(_, f)| f.held.is_none())
        .map(|(i, _)| first_index + i)
        .collect();
    if let (Some(a), Some(b)) = (missing.first(), missing.last()) {
        return Err(ReviewError::Gone(format!(
            "{} frames of the range (indices {a} to {b}) no longer hold their volumes (dropped for memory): export from index {} on, or the PNGs (export.tar)",
            missing.len(),
            b + 1
        )));
    }
    let volumes: Vec<Arc<Volume>> = frames
        .iter()
        .filter_map(|f| f.held.as_ref().map(|h| h.volume.clone()))
        .collect();
    file::encode_sequence(
        &volumes,
        FileFormat::Nrrd,
        &WriteOptions::default(),
        "ring.seq.nrrd",
    )
    .map_err(|e| match e.kind {
        file::FileErrorKind::MixedFrames { index, what } => ReviewError::Gone(format!(
            "the ring changed its {what} at index {}: export the frames before or after it",
            first_index + index
        )),
        _ => ReviewError::Encode(e.to_string()),
    })
}

/// One entry of the tar's `index.json`.
#[derive(Debug, Serialize)]
struct TarEntry {
    file: String,
    /// The planes of the frame (grey + alpha, side by side), when they were kept.
    planes: Option<String>,
    index: usize,
    frame: u64,
    sequence: u64,
    timestamp_us: u64,
    t_s: f64,
    settings: Settings,
}

/// The frames as PNGs (and their planes where kept) in a tar, with `index.json`.
pub fn png_tar(frames: &[CineFrame], first_index: usize) -> Result<Vec<u8>, ReviewError> {
    let mut out = Vec::new();
    let mut index = Vec::with_capacity(frames.len());
    let t0 = frames.first().map_or(0, |f| f.t_us);
    for (k, f) in frames.iter().enumerate() {
        let i = first_index + k;
        let name = format!("frame_{i:05}.png");
        tar_entry(&mut out, &name, &frame_png(f, None)?)?;
        let planes = match &f.planes {
            Some(p) => {
                let n = format!("planes_{i:05}.png");
                tar_entry(&mut out, &n, &p.png())?;
                Some(n)
            }
            None => None,
        };
        let m = &f.published.meta;
        index.push(TarEntry {
            file: name,
            planes,
            index: i,
            frame: m.frame,
            sequence: m.sequence,
            timestamp_us: m.timestamp_us,
            t_s: (f.t_us - t0) as f64 * 1e-6,
            settings: m.settings,
        });
    }
    let json = serde_json::to_vec_pretty(&index).map_err(|e| ReviewError::Encode(e.to_string()))?;
    tar_entry(&mut out, "index.json", &json)?;
    // End of archive: two zero blocks.
    out.resize(out.len() + 1024, 0);
    Ok(out)
}

/// Appends one regular file to a POSIX ustar archive.
fn tar_entry(out: &mut Vec<u8>, name: &str, data: &[u8]) -> Result<(), ReviewError> {
    if name.len() > 99 || !name.is_ascii() {
        return Err(ReviewError::Encode(format!("tar name {name:?}")));
    }
    let mut h = [0u8; 512];
    let put = |h: &mut [u8; 512], at: usize, s: &[u8]| h[at..at + s.len()].copy_from_slice(s);
    put(&mut h, 0, name.as_bytes());
    put(&mut h, 100, b"0000644\0");
    put(&mut h, 108, b"0000000\0");
    put(&mut h, 116, b"0000000\0");
    put(&mut h, 124, format!("{:011o}\0", data.len()).as_bytes());
    let mtime = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    put(&mut h, 136, format!("{mtime:011o}\0").as_bytes());
    put(&mut h, 148, b"        ");
    h[156] = b'0';
    put(&mut h, 257, b"ustar\0");
    put(&mut h, 263, b"00");
    let sum: u32 = h.iter().map(|&b| u32::from(b)).sum();
    put(&mut h, 148, format!("{sum:06o}\0 ").as_bytes());
    out.extend_from_slice(&h);
    out.extend_from_slice(data);
    out.resize(out.len().div_ceil(512) * 512, 0);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::super::ring::tests::frame;
    use super::*;

    /// Reads back a ustar archive: names and contents, checksums verified.
    fn untar(mut b: &[u8]) -> Vec<(String, Vec<u8>)> {
        let mut files = Vec::new();
        while b.len() >= 512 && b[..512].iter().any(|&x| x != 0) {
            let h = &b[..512];
            let name =
                String::from_utf8(h[..100].split(|&c| c == 0).next().unwrap().to_vec()).unwrap();
            let octal = |s: &[u8]| {
                u64::from_str_radix(std::str::from_utf8(s).unwrap().trim_matches(['\0', ' ']), 8)
                    .unwrap()
            };
            let size = octal(&h[124..136]) as usize;
            let mut sum: u64 = h.iter().map(|&x| u64::from(x)).sum();
            sum -= h[148..156].iter().map(|&x| u64::from(x)).sum::<u64>();
            sum += 8 * u64::from(b' ');
            assert_eq!(sum, octal(&h[148..156]), "checksum of {name}");
            assert_eq!(&h[257..263], b"ustar\0");
            files.push((name, b[512..512 + size].to_vec()));
            b = &b[512 + size.div_ceil(512) * 512..];
        }
        files
    }

    #[test]
    fn pngs_go_into_a_readable_tar_with_their_index() {
        let frames: Vec<CineFrame> = (0..3)
            .map(|k| CineFrame {
                t_us: k * 40_000,
                ..frame(k, k * 40_000, 8, 0)
            })
            .collect();
        let tar = png_tar(&frames, 4).unwrap();
        assert_eq!(tar.len() % 512, 0);
        let files = untar(&tar);
        let names: Vec<&str> = files.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(
            names,
            [
                "frame_00004.png",
                "frame_00005.png",
                "frame_00006.png",
                "index.json"
            ]
        );
        let img = image::load_from_memory(&files[0].1).unwrap();
        assert_eq!((img.width(), img.height()), (1, 1));
        let index: serde_json::Value = serde_json::from_slice(&files[3].1).unwrap();
        assert_eq!(index[2]["index"], 6);
        assert_eq!(index[1]["t_s"], 0.04);
    }

    #[test]
    fn sequences_need_every_volume() {
        let mut frames: Vec<CineFrame> = (0..4).map(|k| frame(k, k * 40_000, 8, 0)).collect();
        let seq = sequence(&frames, 0).unwrap();
        let back = file::read_bytes(&seq, "x.seq.nrrd", &file::ReadOptions::default()).unwrap();
        assert_eq!(back.frame_count, 4);
        frames[1].held = None;
        let e = sequence(&frames, 10).unwrap_err();
        assert!(
            e.to_string().contains("indices 11 to 11") && e.to_string().contains("from index 12"),
            "{e}"
        );
        assert!(frame_exr(&frames[1], None).is_err());
        assert!(frame_exr(&frames[0], None).is_ok());
    }
}
