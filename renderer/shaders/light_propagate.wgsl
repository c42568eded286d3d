// Light propagation (ILLUMINATION.md, "Light propagation"): the gather from where the light
// came from with a dyadic binomial kernel, and the slab's light transmittance along the oblique
// light path. Mirrors cpu::light_propagate and cpu::light_attenuate.

// Binomial weight C(2p, j)/4^p for p ≤ 2 (exact dyadic values: a transparent scene keeps L = 1).
fn binomial(p: i32, j: i32) -> f32 {
    if (p == 0) {
        return 1.0;
    }
    if (p == 1) {
        return select(0.25, 0.5, j == 1);
    }
    if (j == 2) {
        return 0.375;
    }
    return select(0.0625, 0.25, j == 1 || j == 3);
}

// L_q[m] = Σ_b w_b Σ_a w_a L'[m + offset + (a, b)]; rows first, as the CPU's separable passes.
fn light_propagate(m: vec2<i32>) -> f32 {
    let p = st.off.z;
    let s = m + st.off.xy;
    var sum = 0.0;
    for (var b = -p; b <= p; b++) {
        var row = 0.0;
        for (var a = -p; a <= p; a++) {
            row += binomial(p, a + p) * light_at(st.buf.x, s.x + a, s.y + b);
        }
        sum += binomial(p, b + p) * row;
    }
    return sum;
}

// t_q at cell m: exp(−Σ od · path_scale) over the slab's segments along the light path.
fn light_attenuate(m: vec2<i32>) -> f32 {
    let cell = vec2<f32>(f32(fr.grid0.x + m.x), f32(fr.grid0.y + m.y)) + vec2<f32>(0.5) - st.frac.xy;
    let n1 = f32(N_SUB + 1u);
    var s: array<f32, MAX_LATTICE>;
    var count = N_SUB + 1u;
    if (USE_PI) {
        count = N_SUB + 2u;
    }
    for (var i = 0u; i < count; i++) {
        let u = f32(i) / n1;
        let pp = cell - fr.delta.xy * u;
        let z = st.z.x + fr.misc.x * fr.delta.w * f32(i);
        s[i] = sample_scalar(index_pos(pp, z));
    }
    var od = 0.0;
    for (var i = 0u; i <= N_SUB; i++) {
        od += segment(&s, i).w;
    }
    return exp(-od * fr.light_dir.w);
}
