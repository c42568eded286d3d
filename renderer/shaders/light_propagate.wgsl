// Light propagation (ILLUMINATION.md, "Light propagation"): the gather from where the light
// came from with a dyadic binomial kernel, and the slab's light transmittance along the oblique
// light path, for one light of the pass per dispatch; and reading the light buffers (CH values
// per cell: 1 scalar, 3 RGB). Mirrors reference::light_propagate and reference::light_attenuate.

// Light `l`'s value at cell (x, y) of the buffer at `base`, 1 outside it; a scalar buffer is
// read as grey.
fn light_at(l: u32, base: u32, x: i32, y: i32) -> vec3<f32> {
    let g = fr.lights[l].grid;
    if (x < 0 || y < 0 || x >= g.z || y >= g.w) {
        return vec3<f32>(1.0);
    }
    let cell = u32(y * g.z + x);
    if (CH == 1u) {
        return vec3<f32>(light[base + cell]);
    }
    let i = base + 3u * cell;
    return vec3<f32>(light[i], light[i + 1u], light[i + 2u]);
}

fn light_store(base: u32, cell: u32, v: vec3<f32>) {
    if (CH == 1u) {
        light[base + cell] = v.x;
        return;
    }
    let i = base + 3u * cell;
    light[i] = v.x;
    light[i + 1u] = v.y;
    light[i + 2u] = v.z;
}

// Bilinear light read at continuous cell coordinate g, 1 outside the buffer (reference::light_read).
fn light_read(l: u32, base: u32, g: vec2<f32>) -> vec3<f32> {
    let g0 = floor(g);
    let f = g - g0;
    let x = i32(g0.x);
    let y = i32(g0.y);
    let a = light_at(l, base, x, y);
    let b = light_at(l, base, x + 1, y);
    let c = light_at(l, base, x, y + 1);
    let d = light_at(l, base, x + 1, y + 1);
    let top = a + f.x * (b - a);
    let bot = c + f.x * (d - c);
    return top + f.y * (bot - top);
}

// Continuous cell coordinate of plane-pixel point pp on light l's plane with fractional shear `frac`.
fn grid_coord(l: u32, pp: vec2<f32>, frac: vec2<f32>) -> vec2<f32> {
    let lu = fr.lights[l];
    return (pp - lu.delta.zw) / f32(lu.grid.x) - vec2<f32>(0.5) + frac;
}

// Plane-pixel position of cell coordinate c of light lu (reference: LightPlan::cell_pp).
fn cell_pp(lu: LightU, c: vec2<f32>) -> vec2<f32> {
    return lu.delta.zw + f32(lu.grid.x) * c;
}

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

// L_q[m] = Σ_b w_b Σ_a w_a L'[m + offset + (a, b)] of this dispatch's light; rows first, as the
// CPU's separable passes.
fn light_propagate(m: vec2<i32>) -> vec3<f32> {
    let l = st.buf.w;
    let p = st.off.z;
    let s = m + st.off.xy;
    var sum = vec3<f32>(0.0);
    for (var b = -p; b <= p; b++) {
        var row = vec3<f32>(0.0);
        for (var a = -p; a <= p; a++) {
            row += binomial(p, a + p) * light_at(l, st.buf.x, s.x + a, s.y + b);
        }
        sum += binomial(p, b + p) * row;
    }
    return sum;
}

// The light's optical depth per channel over segment i: the eye's own, or the TF's light
// extinction (reference::light_depth).
fn light_depth(s: ptr<function, array<f32, MAX_LATTICE>>, i: u32) -> vec3<f32> {
    if (!OWN_EXT) {
        return vec3<f32>(segment(s, i).w);
    }
    if ((*s)[i] < 0.0) {
        return vec3<f32>(0.0);
    }
    let e = segment_ends(s, i);
    if (USE_PI) {
        return pi_plane(e.x, e.y, i32(fr.dims.w)).rgb;
    }
    return tf_row(e.x, 1).rgb * fr.lattice.y;
}

// t_q at cell m of this dispatch's light: exp(−Σ od · path_scale) over the slab's segments
// along the light path, per channel.
fn light_attenuate(m: vec2<i32>) -> vec3<f32> {
    let lu = fr.lights[st.buf.w];
    let cell = vec2<f32>(f32(m.x), f32(m.y)) + vec2<f32>(0.5) - st.frac.xy;
    let n1 = f32(N_SUB + 1u);
    var s: array<f32, MAX_LATTICE>;
    for (var i = 0u; i < lattice_count(); i++) {
        let u = f32(i) / n1;
        let pp = cell_pp(lu, cell - lu.delta.xy * u);
        let z = st.z.x + fr.shade.w * fr.lattice.y * f32(i);
        s[i] = sample_scalar(index_pos(pp, z));
    }
    var od = vec3<f32>(0.0);
    for (var i = 0u; i <= N_SUB; i++) {
        od += light_depth(&s, i);
    }
    return exp(-od * lu.dir.w);
}
