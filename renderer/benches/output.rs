//! What a live frame's output costs after it is rendered: the sRGB conversion and the image
//! encodings, side by side in one run, on a CPU-path frame of the built-in heart scene (the
//! image the dashboard receives). The encoders run on the render thread after every frame, so
//! their time is part of the frame's deadline.
//!
//! Columns: the sRGB conversion by the curve's formula (`powf` per channel) and by the exact
//! table the product uses; PNG; the live JPEG as it was (the curve, then the `image` crate's
//! encoder) and as it is (the table, then `jpeg-encoder`), both 4:4:4 at the server's default
//! quality. Times are medians.
//!
//! `cargo bench -p renderer --bench output -- [--viewports 256,512] [--reps N]`

mod common;

use common::{flag, flag_list, load_average, time};
use renderer::output::{self, srgb8_curve};
use renderer::{BackendKind, Frame, Renderer, Scene, Viewport};

/// The server's default live JPEG quality.
const QUALITY: u8 = 85;

fn rgb(frame: &Frame, f: impl Fn(f32) -> u8) -> Vec<u8> {
    frame
        .rgba
        .chunks_exact(4)
        .flat_map(|p| [f(p[0]), f(p[1]), f(p[2])])
        .collect()
}

fn main() {
    let viewports = flag_list("--viewports", &[256, 512]);
    let reps: usize = flag("--reps").and_then(|s| s.parse().ok()).unwrap_or(21);
    println!("load average at start: {}", load_average());
    let spec =
        simulator::phantom::PhantomSpec::new(simulator::phantom::PhantomKind::Heart, [128; 3]);
    let volume = simulator::phantom::generate(&spec, 0.1, 7);
    let mut r = Renderer::new(BackendKind::Cpu).expect("CPU path");
    println!(
        "| viewport | sRGB by the curve | sRGB by the table | PNG | JPEG before: curve + image | JPEG now: table + jpeg-encoder | JPEG bytes, image / jpeg-encoder |"
    );
    println!("|---|---:|---:|---:|---:|---:|---:|");
    for w in viewports {
        let mut scene = Scene::builtin("heart").expect("builtin");
        scene.viewport = Viewport {
            width: w,
            height: w,
        };
        let frame = r.render(&volume, &scene).expect("render");
        let curve = time(reps, || rgb(&frame, srgb8_curve));
        let table = time(reps, || output::to_srgb8_rgb(&frame));
        let png = time(reps, || output::encode_png(&frame).expect("png"));
        let srgb = output::to_srgb8_rgb(&frame);
        assert_eq!(srgb, rgb(&frame, srgb8_curve), "the table is the curve");
        let image_jpeg = || {
            let mut out = Vec::new();
            image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, QUALITY)
                .encode(&srgb, w, w, image::ExtendedColorType::Rgb8)
                .expect("jpeg");
            out
        };
        // Before: the curve's conversion, then the `image` crate's encoder.
        let old = time(reps, image_jpeg) + curve;
        let new = time(reps, || output::encode_jpeg(&frame, QUALITY).expect("jpeg"));
        let bytes_new = output::encode_jpeg(&frame, QUALITY).expect("jpeg").len();
        let ms = |s: f64| format!("{:.2} ms", s * 1e3);
        println!(
            "| {w}² | {} | {} ({:.1}× faster) | {} | {} | {} ({:.1}× faster) | {} / {} |",
            ms(curve),
            ms(table),
            curve / table,
            ms(png),
            ms(old),
            ms(new),
            old / new,
            image_jpeg().len(),
            bytes_new
        );
    }
}
