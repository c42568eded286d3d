// Eye compositing of one slab (ILLUMINATION.md, "Compositing" and "Shading"): shade every
// tissue sample with the light it receives from each light of the pass and composite it into
// the pixel's [C.rgb, T]. Mirrors reference::eye_composite.

fn eye_composite(px: u32, py: u32) {
    let idx = fr.view.w + py * fr.view.x + px;
    var a = acc[idx];
    if (FTB && a.w < fr.shade.z) {
        return;
    }
    let n1 = f32(N_SUB + 1u);
    let z0 = st.z.y;
    let dz = fr.shade.w * fr.lattice.y;
    var s: array<f32, MAX_LATTICE>;
    for (var i = 0u; i < lattice_count(); i++) {
        let z = z0 + dz * f32(i);
        s[i] = sample_scalar(index_pos(ray_pp(px, py, z), z));
    }
    let ka = fr.shade.x;
    let kd = fr.shade.y;
    var t_local = 1.0;
    for (var i = 0u; i <= N_SUB; i++) {
        let seg = segment(&s, i);
        let alpha = opacity(seg.w);
        var shade = vec3<f32>(ka);
        if (N_LIGHTS > 0u) {
            let pp = ray_pp(px, py, z0 + dz * f32(i));
            // Σ_l I_l · L_l (the lerp of paper SCS per light).
            var e = vec3<f32>(0.0);
            for (var l = 0u; l < N_LIGHTS; l++) {
                var lk = light_read(l, st.eye_buf[l].x, grid_coord(l, pp, st.eye_frac[l].xy));
                if (PAPER && (st.off.w & FLAG_EYE_NEXT) != 0) {
                    let l1 = light_read(l, st.eye_buf[l].y, grid_coord(l, pp, st.eye_frac[l].zw));
                    lk = lk + (f32(i) / n1) * (l1 - lk);
                }
                e += lk * fr.lights[l].radiance.rgb;
            }
            var f = t_local * (1.0 - 0.5 * alpha);
            if (PAPER) {
                f = 1.0;
            }
            shade = vec3<f32>(ka) + kd * f * e;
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
