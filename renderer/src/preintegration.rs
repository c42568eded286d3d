//! The pre-integration table `P_Δ(s_f, s_b)`: for a segment of length `Δ` along which the scalar
//! goes linearly from `s_f` (the end nearer the viewer) to `s_b`, the premultiplied colour
//! `∫ c·τ·e^(−∫τ)` and the optical depth `∫τ` (ILLUMINATION.md, "Pre-integrated ICS and SCS").
//! No lighting inside the table (paper §3.1). Built in f64, stored f32, cached by (TF version, Δ).
//!
//! Build method (the incremental idea of Lum, Wilson & Ma 2004, made exact): the TF is piecewise
//! linear between table entries, so a segment from entry `i` to entry `j` is the front-to-back
//! composition of `|j − i|` elementary segments of length `Δ/|j − i|`, each spanning one TF
//! interval. For a fixed difference `n = |j − i|` every entry is a window of `n` consecutive
//! elementary segments; windows are composed from per-block prefix and suffix products (block
//! size `n`), so each difference costs O(K) compositions and the table O(K²), with no division by
//! `1 − α` (which would blow up where the light is absorbed). The diagonal uses the closed form.
//!
//! A TF with chromatic extinction adds a second plane: the light's optical depth per channel
//! `∫τ_c` over the same segments (the exact integral of the piecewise-linear `τ_c`, from
//! prefix sums in f64), which the light attenuation reads instead of `∫τ`.

use crate::tf_table::{TF_TABLE_SIZE, TfTable, opacity};
use rayon::prelude::*;
use std::time::Instant;

/// Optical depth per quadrature sub-step of an elementary segment.
const SUBSTEP_OD: f64 = 0.02;
/// Bounds on the sub-steps per elementary segment (bounds the build time).
const MIN_SUBSTEPS: usize = 4;
const MAX_SUBSTEPS: usize = 128;
/// Once a segment's optical depth exceeds this its remaining colour is below 1e-20.
const OD_SATURATED: f64 = 46.0;

/// A composable segment: premultiplied colour and optical depth.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
struct Seg {
    c: [f64; 3],
    od: f64,
}

/// Front-to-back composition: `front` then `back`.
#[inline]
fn compose(front: Seg, back: Seg) -> Seg {
    let t = (-front.od).exp();
    Seg {
        c: std::array::from_fn(|i| front.c[i] + t * back.c[i]),
        od: front.od + back.od,
    }
}

/// One TF interval traversed from entry `a` to entry `b` (adjacent) over length `h`.
fn elementary(tf: &TfTable, a: usize, b: usize, h: f64) -> Seg {
    let (ea, eb) = (tf.entries[a], tf.entries[b]);
    let od_total = 0.5 * h * (ea[3] + eb[3]);
    let m = ((ea[3].max(eb[3]) * h / SUBSTEP_OD).ceil() as usize).clamp(MIN_SUBSTEPS, MAX_SUBSTEPS);
    let lerp = |u: f64| -> [f64; 4] { std::array::from_fn(|i| ea[i] + u * (eb[i] - ea[i])) };
    let mut c = [0.0; 3];
    let mut od = 0.0;
    for k in 0..m {
        if od > OD_SATURATED {
            break;
        }
        let (u0, um, u1) = (
            k as f64 / m as f64,
            (k as f64 + 0.5) / m as f64,
            (k + 1) as f64 / m as f64,
        );
        let (p0, pm, p1) = (lerp(u0), lerp(um), lerp(u1));
        // Exact optical depth of linear τ; colour weighted (Simpson) by the emission density c·τ
        // times the transmittance inside the sub-step, so a sub-step that is itself nearly
        // opaque takes the colour of its front.
        let hs = h / m as f64;
        let od_s = 0.5 * hs * (p0[3] + p1[3]);
        let od_half = 0.25 * hs * (p0[3] + pm[3]);
        let w = [p0[3], 4.0 * pm[3] * (-od_half).exp(), p1[3] * (-od_s).exp()];
        let wsum = w[0] + w[1] + w[2];
        let t = (-od).exp();
        let a_s = opacity(od_s);
        for i in 0..3 {
            let col = if wsum > 0.0 {
                (p0[i] * w[0] + pm[i] * w[1] + p1[i] * w[2]) / wsum
            } else {
                pm[i]
            };
            c[i] += t * col * a_s;
        }
        od += od_s;
    }
    Seg { c, od: od_total }
}

/// Entries of all windows of length `n` over `segs` (block prefix/suffix products).
fn windows(segs: &[Seg], n: usize) -> Vec<Seg> {
    let len = segs.len();
    let mut prefix = vec![Seg::default(); len];
    let mut suffix = vec![Seg::default(); len];
    let mut start = 0;
    while start < len {
        let end = (start + n).min(len);
        prefix[start] = segs[start];
        for i in start + 1..end {
            prefix[i] = compose(prefix[i - 1], segs[i]);
        }
        suffix[end - 1] = segs[end - 1];
        for i in (start..end - 1).rev() {
            suffix[i] = compose(segs[i], suffix[i + 1]);
        }
        start = end;
    }
    (0..=len - n)
        .map(|i| {
            let last = i + n - 1;
            if i % n == 0 {
                prefix[last]
            } else {
                compose(suffix[i], prefix[last])
            }
        })
        .collect()
}

/// The table, `[r, g, b, ∫τ]` f32 per entry; entry `(i, j)` (s_f = i/(K−1), s_b = j/(K−1)) is
/// at `data[j·K + i]` — texel `(x = i, y = j)` of the GPU texture.
#[derive(Debug, Clone, PartialEq)]
pub struct PreintegrationTable {
    pub size: usize,
    pub delta: f64,
    pub tf_version: u64,
    pub data: Vec<[f32; 4]>,
    /// `∫τ` alone per entry (the last channel of `data`): what a light without an extinction
    /// of its own reads, from a quarter of the memory.
    pub optical_depth: Vec<f32>,
    /// `[∫τ_r, ∫τ_g, ∫τ_b, 0]` per entry (same layout as `data`), only when the TF's light
    /// extinction differs from τ ([`TfTable::light`]).
    pub light: Option<Vec<[f32; 4]>>,
}

/// The light's optical depth per channel over every segment `(i, j)` of length `delta`.
fn light_plane(tf: &TfTable, delta: f64) -> Option<Vec<[f32; 4]>> {
    let l = tf.light.as_ref()?;
    let k = l.len();
    // prefix[m] = ∫ τ_c from entry 0 to entry m in units of entries (trapezoids: τ_c is linear
    // between entries).
    let mut prefix = vec![[0.0f64; 3]; k];
    for m in 1..k {
        prefix[m] = std::array::from_fn(|c| prefix[m - 1][c] + 0.5 * (l[m - 1][c] + l[m][c]));
    }
    let mut out = vec![[0f32; 4]; k * k];
    for j in 0..k {
        for i in 0..k {
            let od: [f64; 3] = if i == j {
                l[i].map(|t| t * delta)
            } else {
                let n = i.abs_diff(j) as f64;
                std::array::from_fn(|c| (prefix[i][c] - prefix[j][c]).abs() * delta / n)
            };
            out[j * k + i] = [od[0] as f32, od[1] as f32, od[2] as f32, 0.0];
        }
    }
    Some(out)
}

impl PreintegrationTable {
    /// Builds the table for segment length `delta` (voxel units).
    pub fn build(tf: &TfTable, tf_version: u64, delta: f64) -> PreintegrationTable {
        let k = tf.entries.len();
        debug_assert_eq!(k, TF_TABLE_SIZE);
        let mut data = vec![[0f32; 4]; k * k];
        for i in 0..k {
            let e = tf.entries[i];
            let od = e[3] * delta;
            let a = opacity(od);
            data[i * k + i] = [
                (e[0] * a) as f32,
                (e[1] * a) as f32,
                (e[2] * a) as f32,
                od as f32,
            ];
        }
        // Per difference n: forward windows (i < j) and backward windows (i > j).
        let rows: Vec<(usize, Vec<Seg>, Vec<Seg>)> = (1..k)
            .into_par_iter()
            .map(|n| {
                let h = delta / n as f64;
                let fwd: Vec<Seg> = (0..k - 1).map(|m| elementary(tf, m, m + 1, h)).collect();
                // Backward sequence in traversal order: K−1 → K−2 → … → 0.
                let bwd: Vec<Seg> = (0..k - 1)
                    .map(|q| elementary(tf, k - 1 - q, k - 2 - q, h))
                    .collect();
                (n, windows(&fwd, n), windows(&bwd, n))
            })
            .collect();
        let pack = |s: Seg| [s.c[0] as f32, s.c[1] as f32, s.c[2] as f32, s.od as f32];
        for (n, fwd, bwd) in rows {
            for (i, s) in fwd.into_iter().enumerate() {
                let j = i + n;
                data[j * k + i] = pack(s);
            }
            for (q, s) in bwd.into_iter().enumerate() {
                // Window q starts at entry K−1−q and ends n entries lower.
                let i = k - 1 - q;
                let j = i - n;
                data[j * k + i] = pack(s);
            }
        }
        PreintegrationTable {
            size: k,
            delta,
            tf_version,
            optical_depth: data.iter().map(|e| e[3]).collect(),
            data,
            light: light_plane(tf, delta),
        }
    }

    /// The light's optical depth per channel at `(s_f, s_b)` (bilinear, f64); `∫τ` in every
    /// channel when the TF has no light extinction of its own.
    #[inline]
    pub fn lookup_light(&self, s_f: f64, s_b: f64) -> [f64; 3] {
        match &self.light {
            Some(plane) => {
                let e = self.bilinear(plane, s_f, s_b);
                [e[0], e[1], e[2]]
            }
            None => [self.lookup(s_f, s_b)[3]; 3],
        }
    }

    /// Bilinear lookup (f64) at `(s_f, s_b)`: `[r, g, b, ∫τ]`.
    #[inline]
    pub fn lookup(&self, s_f: f64, s_b: f64) -> [f64; 4] {
        self.bilinear(&self.data, s_f, s_b)
    }

    /// Bilinear interpolation of `plane` (this table's size) at `(s_f, s_b)`.
    #[inline]
    fn bilinear(&self, plane: &[[f32; 4]], s_f: f64, s_b: f64) -> [f64; 4] {
        let k = self.size;
        let x = s_f.clamp(0.0, 1.0) * (k - 1) as f64;
        let y = s_b.clamp(0.0, 1.0) * (k - 1) as f64;
        let (i, j) = (
            (x.floor() as usize).min(k - 2),
            (y.floor() as usize).min(k - 2),
        );
        let (fx, fy) = (x - i as f64, y - j as f64);
        let at = |i: usize, j: usize| plane[j * k + i];
        let (a, b, c, d) = (at(i, j), at(i + 1, j), at(i, j + 1), at(i + 1, j + 1));
        std::array::from_fn(|ch| {
            let top = f64::from(a[ch]) + fx * (f64::from(b[ch]) - f64::from(a[ch]));
            let bot = f64::from(c[ch]) + fx * (f64::from(d[ch]) - f64::from(c[ch]));
            top + fy * (bot - top)
        })
    }
}

/// Cache of the last table: rebuilt only when the TF version or Δ changes.
#[derive(Debug, Default)]
pub struct PreintegrationCache {
    table: Option<PreintegrationTable>,
}

impl PreintegrationCache {
    /// The table for `(tf_version, delta)`; returns whether it was rebuilt and the build time (s).
    pub fn get(
        &mut self,
        tf: &TfTable,
        tf_version: u64,
        delta: f64,
    ) -> (&PreintegrationTable, bool, f64) {
        let fresh =
            matches!(&self.table, Some(t) if t.tf_version == tf_version && t.delta == delta);
        let mut secs = 0.0;
        if !fresh {
            let t0 = Instant::now();
            self.table = Some(PreintegrationTable::build(tf, tf_version, delta));
            secs = t0.elapsed().as_secs_f64();
        }
        match &self.table {
            Some(t) => (t, !fresh, secs),
            None => unreachable!("table was just built"),
        }
    }
}

/// Brute-force reference: `steps` midpoint steps of constant τ and colour (tests, docs).
pub fn brute_force(tf: &TfTable, s_f: f64, s_b: f64, delta: f64, steps: usize) -> [f64; 4] {
    let h = delta / steps as f64;
    let mut c = [0.0; 3];
    let mut t = 1.0f64;
    let mut od = 0.0;
    for k in 0..steps {
        let u = (k as f64 + 0.5) / steps as f64;
        let e = tf.sample(s_f + u * (s_b - s_f));
        let a = opacity(e[3] * h);
        for i in 0..3 {
            c[i] += t * e[i] * a;
        }
        t *= 1.0 - a;
        od += e[3] * h;
    }
    [c[0], c[1], c[2], od]
}
