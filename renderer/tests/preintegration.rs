//! The pre-integration table against a brute-force integral of 4096 steps per segment (≤ 1e-4),
//! the closed-form diagonal, TF steps, α_ref = 0 and α_ref = 1; and the cache rule (rebuilt only
//! when the TF or Δ changes).

use renderer::preintegration::{PreintegrationCache, PreintegrationTable, brute_force};
use renderer::tf_table::{TAU_MAX, TfTable, opacity};
use renderer::{ControlPoint, TransferFunction};

fn tf_step() -> TransferFunction {
    let cp = |s, c: f32, a| ControlPoint::new(s, [c, 0.5 * c, 1.0 - c], a);
    TransferFunction {
        name: "custom".into(),
        points: vec![
            cp(0.0, 0.0, 0.0),
            cp(0.4, 0.2, 0.0),
            cp(0.4, 0.9, 0.8),
            cp(0.7, 0.4, 0.3),
            cp(0.7, 1.0, 1.0),
            cp(1.0, 1.0, 1.0),
        ],
    }
}

/// `steps` ≥ 1024: the brute force's own error falls as 1/steps²; near a steep TF step 4096
/// steps are still 1.4e-4 off the converged value while the table is 3e-5 off, so use more there.
fn check(tf: &TransferFunction, delta: f64, tol: f64, steps: usize) -> f64 {
    let t = TfTable::new(tf);
    let p = PreintegrationTable::build(&t, tf.version(), delta);
    let k = p.size;
    let mut worst = 0.0f64;
    // A spread of entries, including the diagonal, both directions and the corners.
    for i in (0..k).step_by(17).chain([k - 1]) {
        for j in (0..k).step_by(13).chain([k - 1, i]) {
            let (sf, sb) = (i as f64 / (k - 1) as f64, j as f64 / (k - 1) as f64);
            let bf = brute_force(&t, sf, sb, delta, steps);
            let e = p.data[j * k + i];
            let alpha_t = opacity(f64::from(e[3]).min(700.0));
            let alpha_b = opacity(bf[3]);
            let mut d = (alpha_t - alpha_b).abs();
            for c in 0..3 {
                d = d.max((f64::from(e[c]) - bf[c]).abs());
            }
            assert!(
                d <= tol,
                "{}: Δ={delta} entry ({i},{j}) differs by {d}: table {e:?} brute {bf:?}",
                tf.name
            );
            worst = worst.max(d);
        }
    }
    worst
}

#[test]
fn table_matches_brute_force_for_presets() {
    for name in TransferFunction::PRESETS {
        for delta in [0.25, 1.0, 3.0] {
            let w = check(&TransferFunction::preset(name).unwrap(), delta, 1e-4, 4096);
            eprintln!("{name} Δ={delta}: worst {w:.2e}");
        }
    }
}

#[test]
fn table_matches_brute_force_across_tf_steps() {
    for delta in [0.1, 1.0, 4.0] {
        let w = check(&tf_step(), delta, 1e-4, 65536);
        eprintln!("steps Δ={delta}: worst {w:.2e}");
    }
}

#[test]
fn diagonal_is_the_closed_form() {
    let tf = tf_step();
    let t = TfTable::new(&tf);
    let delta = 0.7;
    let p = PreintegrationTable::build(&t, tf.version(), delta);
    let k = p.size;
    for i in 0..k {
        let e = t.entries[i];
        let a = opacity(e[3] * delta);
        let got = p.data[i * k + i];
        for c in 0..3 {
            assert!((f64::from(got[c]) - e[c] * a).abs() < 1e-6, "entry {i}");
        }
        assert!((f64::from(got[3]) - e[3] * delta).abs() <= 1e-6 * (1.0 + e[3] * delta));
    }
}

#[test]
fn alpha_ref_zero_and_one() {
    // α_ref = 0: the table is exactly zero.
    let tf0 = TransferFunction::constant([1.0, 0.5, 0.2], 0.0);
    let t0 = TfTable::new(&tf0);
    let p0 = PreintegrationTable::build(&t0, tf0.version(), 1.0);
    assert!(p0.data.iter().all(|e| *e == [0.0; 4]));
    // α_ref = 1: τ is clamped to 1e4, every segment is opaque with the TF colour, all finite.
    let tf1 = TransferFunction::constant([1.0, 0.5, 0.2], 1.0);
    let t1 = TfTable::new(&tf1);
    for delta in [0.01, 1.0, 8.0] {
        let p1 = PreintegrationTable::build(&t1, tf1.version(), delta);
        for e in &p1.data {
            assert!(e.iter().all(|v| v.is_finite()));
            assert!(
                (e[0] - 1.0).abs() < 1e-6 && (e[1] - 0.5).abs() < 1e-6 && (e[2] - 0.2).abs() < 1e-6,
                "{e:?}"
            );
            assert!((f64::from(e[3]) - TAU_MAX * delta).abs() <= 1e-3 * TAU_MAX * delta);
        }
    }
    check(&tf1, 0.01, 1e-4, 4096);
}

#[test]
fn cache_rebuilds_only_on_tf_or_delta_change() {
    let tf = TransferFunction::preset("soft").unwrap();
    let t = TfTable::new(&tf);
    let mut cache = PreintegrationCache::default();
    assert!(cache.get(&t, tf.version(), 1.0).1);
    assert!(!cache.get(&t, tf.version(), 1.0).1);
    assert!(cache.get(&t, tf.version(), 0.5).1);
    let tf2 = TransferFunction::preset("sharp").unwrap();
    let t2 = TfTable::new(&tf2);
    let (_, rebuilt, secs) = cache.get(&t2, tf2.version(), 0.5);
    assert!(rebuilt && secs > 0.0);
}
