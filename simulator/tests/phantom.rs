//! Phantom, echo model and scan conversion: determinism, sector mask, scan-conversion error,
//! Rayleigh speckle, ejection fraction. Sizes are small (≤ 64³) so debug builds stay fast.

use protocol::{ScalarType, Voxels};
use simulator::acoustic::{BeamGrid, Layout, ScanConverter, SectorParams};
use simulator::echo::{EchoParams, RAYLEIGH_STD_OVER_MEAN, STATIC_KEY, SpeckleField};
use simulator::phantom::{
    Generator, PhantomKind, PhantomSpec, generate, lv_cavity_volume_ml, measure_lv_cavity_ml,
};

fn pool(threads: usize) -> rayon::ThreadPool {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap()
}

#[test]
fn same_inputs_give_identical_bytes_across_thread_counts() {
    let spec = PhantomSpec::new(PhantomKind::Heart, [40, 36, 44]);
    let a = pool(1).install(|| generate(&spec, 0.31, 42));
    let b = pool(3).install(|| generate(&spec, 0.31, 42));
    assert_eq!(a, b);
    let c = generate(&spec, 0.31, 43);
    let d = generate(&spec, 0.35, 42);
    let Voxels::U8(va) = &a.voxels else { panic!() };
    let Voxels::U8(vc) = &c.voxels else { panic!() };
    let Voxels::U8(vd) = &d.voxels else { panic!() };
    let differ = |x: &[u8], y: &[u8]| x.iter().zip(y).filter(|(p, q)| p != q).count();
    // Another seed changes the speckle almost everywhere inside the sector; another time moves
    // the heart and decorrelates the blood speckle.
    assert!(differ(va, vc) > va.len() / 4, "{}", differ(va, vc));
    assert!(differ(va, vd) > va.len() / 20, "{}", differ(va, vd));
    // All scalar types are deterministic too.
    for scalar in [ScalarType::U16, ScalarType::F32] {
        let s = PhantomSpec {
            scalar,
            ..PhantomSpec::new(PhantomKind::SpherePlane, [24; 3])
        };
        assert_eq!(
            generate(&s, 0.0, 5),
            pool(2).install(|| generate(&s, 0.0, 5))
        );
        assert_eq!(generate(&s, 0.0, 5).scalar_type(), scalar);
    }
}

#[test]
fn voxels_outside_the_sector_are_zero_and_inside_are_not() {
    // Linear echo without speckle: every material has reflectivity ≥ 0.006, so every voxel in
    // the sector is at least 1/255 and the mask is exactly the sector.
    let spec = PhantomSpec {
        echo: EchoParams::none(),
        ..PhantomSpec::new(PhantomKind::Heart, [40, 40, 40])
    };
    let v = generate(&spec, 0.1, 1);
    let g = v.acoustic.expect("sector geometry travels with the volume");
    let layout = spec.layout();
    let (mut inside, mut mismatched) = (0usize, 0usize);
    for k in 0..40 {
        for j in 0..40 {
            for i in 0..40 {
                let c = g.contains(layout.voxel_mm(i, j, k));
                let nonzero = v.normalized_at(i, j, k) > 0.0;
                inside += usize::from(c);
                mismatched += usize::from(c != nonzero);
            }
        }
    }
    assert_eq!(mismatched, 0);
    // The 75°×75° sector fills about a third of its bounding box.
    let frac = inside as f64 / 64_000.0;
    assert!((0.25..0.45).contains(&frac), "sector fraction {frac}");
    // The clean phantom has no sector.
    assert!(
        generate(&PhantomSpec::clean(PhantomKind::Heart, [16; 3]), 0.0, 1)
            .acoustic
            .is_none()
    );
}

/// A smooth function of the position (mm), values in [0.1, 0.9].
fn analytic(p: [f32; 3]) -> f32 {
    0.5 + 0.2 * (p[0] / 17.0).sin() * (p[1] / 23.0).cos() + 0.2 * ((p[2] - 75.0) / 40.0).tanh()
}

/// Max and RMS error of scan-converting `analytic` sampled on a beam grid of the given size.
fn scan_error(beams: u32, samples: u32) -> (f32, f32) {
    let sector = SectorParams {
        beams_azimuth: Some(beams),
        beams_elevation: Some(beams),
        samples_per_beam: Some(samples),
        ..SectorParams::default()
    };
    let layout = Layout::new([48, 48, 48], &sector);
    let grid = BeamGrid::new(&layout, &sector);
    let mut data = vec![0.0f32; grid.len()];
    for j in 0..grid.n_el {
        for i in 0..grid.n_az {
            for k in 0..grid.n_r {
                data[grid.index(k, i, j)] = analytic(grid.sample_mm(k, i, j));
            }
        }
    }
    let conv = ScanConverter::new(&layout, &grid);
    let mut out = vec![0.0f32; 48 * 48 * 48];
    conv.convert(&data, &mut out);
    let (mut max, mut sum2, mut n) = (0.0f32, 0.0f64, 0usize);
    for k in 0..48u32 {
        for j in 0..48u32 {
            for i in 0..48u32 {
                let p = layout.voxel_mm(i, j, k);
                let v = out[(i + 48 * (j + 48 * k)) as usize];
                if layout.geometry.contains(p) {
                    let e = (v - analytic(p)).abs();
                    max = max.max(e);
                    sum2 += f64::from(e * e);
                    n += 1;
                } else {
                    assert_eq!(v, 0.0);
                }
            }
        }
    }
    (max, (sum2 / n as f64).sqrt() as f32)
}

#[test]
fn scan_conversion_of_an_analytic_function_is_second_order_accurate() {
    let (max1, rms1) = scan_error(32, 48);
    let (max2, rms2) = scan_error(64, 96);
    // Trilinear interpolation: error ≤ h²/8 · |f''| per axis. With these grids (lateral step
    // ≤ 4.2 mm at 150 mm, axial 3.1 mm; |f''| ≤ 0.2/17² per mm²) that is ≤ 0.0027 + small terms.
    assert!(max1 < 0.006, "max error {max1}");
    assert!(rms1 < 0.0015, "rms error {rms1}");
    // Halving the grid step divides the error by about four (second order).
    let ratio = rms1 / rms2;
    eprintln!("scan conversion: max {max1} rms {rms1} → max {max2} rms {rms2}");
    assert!(
        (3.0..5.0).contains(&ratio),
        "rms {rms1} → {rms2}, ratio {ratio}"
    );
    assert!(max2 < max1 / 2.5, "max {max1} → {max2}");
}

/// The static speckle field of `seed` on the beam grid of a `dims` volume in the default
/// sector.
fn static_speckle(dims: [u32; 3], seed: u64) -> (BeamGrid, SpeckleField) {
    let sector = SectorParams::default();
    let grid = BeamGrid::new(&Layout::new(dims, &sector), &sector);
    let field = SpeckleField::new(&grid, seed, STATIC_KEY);
    (grid, field)
}

fn std_over_mean(v: &[f32]) -> f64 {
    let n = v.len() as f64;
    let mean = v.iter().map(|&x| f64::from(x)).sum::<f64>() / n;
    let var = v
        .iter()
        .map(|&x| (f64::from(x) - mean).powi(2))
        .sum::<f64>()
        / n;
    var.sqrt() / mean
}

#[test]
fn speckle_envelope_is_rayleigh_before_log_compression() {
    // The raw field.
    let (grid, field) = static_speckle([64, 64, 64], 9);
    let env: Vec<f32> = (0..grid.len()).map(|i| field.envelope(i)).collect();
    let r = std_over_mean(&env);
    eprintln!("field std/mean {r}");
    assert!(
        (r / RAYLEIGH_STD_OVER_MEAN - 1.0).abs() < 0.05,
        "std/mean {r} vs {RAYLEIGH_STD_OVER_MEAN}"
    );
    let mean = env.iter().map(|&x| f64::from(x)).sum::<f64>() / env.len() as f64;
    assert!((mean - 1.0).abs() < 0.02, "envelope mean {mean}");

    // Through the whole pipeline: linear output (no compression), no attenuation, looking at
    // the near field (5–18 mm) where the heart phantom is uniform tissue.
    let spec = PhantomSpec {
        scalar: ScalarType::F32,
        echo: EchoParams {
            speckle: true,
            ..EchoParams::none()
        },
        sector: SectorParams {
            beams_azimuth: Some(48),
            beams_elevation: Some(48),
            ..SectorParams::default()
        },
        ..PhantomSpec::new(PhantomKind::Heart, [64, 64, 64])
    };
    let grid = BeamGrid::new(&spec.layout(), &spec.sector);
    let generator = Generator::new(&spec, 9);
    let beams = generator.beam_data(0.2).unwrap();
    let mut near = Vec::new();
    for k in 0..grid.n_r {
        if grid.range(k) < 18.0 {
            near.extend_from_slice(&beams[grid.index(k, 0, 0)..grid.index(k + 1, 0, 0)]);
        }
    }
    assert!(near.len() > 10_000);
    let r = std_over_mean(&near);
    eprintln!("pipeline std/mean {r} over {} samples", near.len());
    assert!(
        (r / RAYLEIGH_STD_OVER_MEAN - 1.0).abs() < 0.05,
        "pipeline std/mean {r}"
    );
}

/// Lag (mm) at which the envelope autocorrelation falls to 1/2, along range or azimuth, using
/// samples around 75 mm depth.
fn correlation_length(field: &SpeckleField, grid: &BeamGrid, lateral: bool) -> f64 {
    let k_mid = ((75.0 - grid.r_min) / grid.dr()) as usize;
    let env = |k: usize, i: usize, j: usize| f64::from(field.envelope(grid.index(k, i, j)));
    let corr = |lag: usize| {
        let (mut a, mut b) = (Vec::new(), Vec::new());
        for j in 2..grid.n_el - 2 {
            for i in 2..grid.n_az - 2 - lag {
                for k in k_mid - 4..k_mid + 4 {
                    a.push(env(k, i, j));
                    b.push(if lateral {
                        env(k, i + lag, j)
                    } else {
                        env(k + lag, i, j)
                    });
                }
            }
        }
        let n = a.len() as f64;
        let (ma, mb) = (a.iter().sum::<f64>() / n, b.iter().sum::<f64>() / n);
        let cov: f64 = a.iter().zip(&b).map(|(x, y)| (x - ma) * (y - mb)).sum();
        let va: f64 = a.iter().map(|x| (x - ma).powi(2)).sum();
        let vb: f64 = b.iter().map(|y| (y - mb).powi(2)).sum();
        cov / (va * vb).sqrt()
    };
    let step = if lateral {
        75.0 * 2.0 * f64::from(grid.half_az) / (grid.n_az - 1) as f64
    } else {
        f64::from(grid.dr())
    };
    let mut prev = 1.0;
    for lag in 1..6 {
        let c = corr(lag);
        if c < 0.5 {
            let frac = (prev - 0.5) / (prev - c);
            return step * ((lag - 1) as f64 + frac);
        }
        prev = c;
    }
    step * 6.0
}

#[test]
fn speckle_is_longer_laterally_than_axially() {
    let (grid, field) = static_speckle([64, 64, 96], 4);
    let axial = correlation_length(&field, &grid, false);
    let lateral = correlation_length(&field, &grid, true);
    eprintln!("correlation length: lateral {lateral:.2} mm, axial {axial:.2} mm");
    assert!(
        lateral > 1.5 * axial,
        "lateral {lateral} mm vs axial {axial} mm"
    );
}

#[test]
fn cavity_volume_follows_the_ejection_fraction() {
    let period = 60.0 / 72.0;
    let es = period / 3.0;
    // Clean phantom on the Cartesian grid, and the scan-converted sector without speckle.
    for spec in [
        PhantomSpec::clean(PhantomKind::Heart, [64, 64, 64]),
        PhantomSpec {
            echo: EchoParams::none(),
            ..PhantomSpec::new(PhantomKind::Heart, [64, 64, 64])
        },
    ] {
        let measure = |t: f64| measure_lv_cavity_ml(&generate(&spec, t, 3), &spec, t);
        let (edv, esv) = (measure(0.0), measure(es));
        let ef = (edv - esv) / edv;
        eprintln!(
            "sector {}: EDV {edv:.2} ESV {esv:.2} EF {ef:.4}",
            spec.sector.enabled
        );
        assert!(
            (ef / 0.60 - 1.0).abs() < 0.05,
            "sector {}: EDV {edv:.1} mL, ESV {esv:.1} mL, EF {ef:.3}",
            spec.sector.enabled
        );
        // Mid-systole and mid-diastole volumes follow the analytic curve too.
        for t in [0.0, es * 0.5, es, es + 0.3 * (period - es)] {
            let (m, a) = (measure(t), lv_cavity_volume_ml(&spec, t));
            eprintln!("  t {t:.3}: measured {m:.2} analytic {a:.2}");
            assert!(
                (m / a - 1.0).abs() < 0.05,
                "t {t:.3}: measured {m:.1} vs {a:.1} mL"
            );
        }
    }
}

#[test]
fn clean_marschner_lobb_is_the_standard_signal() {
    let spec = PhantomSpec::clean(PhantomKind::MarschnerLobb, [41, 41, 41]);
    let v = generate(&spec, 0.0, 0);
    // Voxel (20, 20, 20) is the centre of [-1, 1]³: ρ = 0.6; voxel (20, 20, 40) is z = 1: 0.2.
    assert!((v.normalized_at(20, 20, 20) - 0.6).abs() < 1.0 / 255.0);
    assert!((v.normalized_at(20, 20, 40) - 0.2).abs() < 1.0 / 255.0);
    let f = v.to_normalized_f32();
    let mean = f.iter().sum::<f32>() / f.len() as f32;
    // The signal's mean over the cube is 0.5·(1 + α)/(1 + α) ≈ 0.5 (the sin term averages out).
    assert!((mean - 0.5).abs() < 0.03, "mean {mean}");
}

#[test]
fn sphere_plane_casts_an_acoustic_shadow() {
    let spec = PhantomSpec::new(PhantomKind::SpherePlane, [48, 48, 48]);
    let v = generate(&spec, 0.0, 2);
    // Plate rows (normalised z 0.5–0.6 → voxel z ≈ 36–38): under the sphere vs. beside it.
    let mean = |x0: u32, x1: u32| {
        let mut s = 0.0;
        let mut n = 0;
        for z in 36..=38 {
            for y in 20..28 {
                for x in x0..x1 {
                    s += v.normalized_at(x, y, z);
                    n += 1;
                }
            }
        }
        s / n as f32
    };
    let under = mean(21, 27);
    let beside = mean(4, 9);
    eprintln!("plate under sphere {under}, beside {beside}");
    assert!(under < beside - 0.1, "under {under} beside {beside}");
}
