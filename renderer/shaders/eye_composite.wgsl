// Eye compositing of one slab (ILLUMINATION.md, "Compositing" and "Shading"): shade every
// tissue sample with the light it receives and composite it into the pixel's [C.rgb, T].
// Mirrors cpu::eye_composite.

fn eye_composite(px: u32, py: u32) {
    let idx = py * fr.view.x + px;
    var a = acc[idx];
    if (FTB && a.w < fr.background.w) {
        return;
    }
    let n1 = f32(N_SUB + 1u);
    let z0 = st.z.y;
    let dz = fr.misc.x * fr.delta.w;
    var s: array<f32, MAX_LATTICE>;
    var count = N_SUB + 1u;
    if (USE_PI) {
        count = N_SUB + 2u;
    }
    for (var i = 0u; i < count; i++) {
        let z = z0 + dz * f32(i);
        s[i] = sample_scalar(index_pos(ray_pp(px, py, z), z));
    }
    let ka = fr.radiance.w;
    var t_local = 1.0;
    for (var i = 0u; i <= N_SUB; i++) {
        let seg = segment(&s, i);
        let alpha = opacity(seg.w);
        var shade = vec3<f32>(ka);
        if (HAS_LIGHT) {
            let pp = ray_pp(px, py, z0 + dz * f32(i));
            let lk = light_read(st.buf.w, grid_coord(pp, st.frac.zw));
            var lseg = lk * t_local * (1.0 - 0.5 * alpha);
            if (PAPER) {
                lseg = lk;
                if ((st.off.w & FLAG_EYE_NEXT) != 0) {
                    let l1 = light_read(st.buf2.x, grid_coord(pp, st.frac_next.xy));
                    lseg = lk + (f32(i) / n1) * (l1 - lk);
                }
            }
            shade = vec3<f32>(ka) + (1.0 - ka) * lseg * fr.radiance.rgb;
        }
        if (FTB) {
            a = vec4<f32>(a.rgb + a.w * seg.rgb * shade, a.w);
        } else {
            a = vec4<f32>(seg.rgb * shade + (1.0 - alpha) * a.rgb, a.w);
        }
        a.w = a.w * (1.0 - alpha);
        t_local = t_local * (1.0 - alpha);
    }
    acc[idx] = a;
}
