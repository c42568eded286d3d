// Shared declarations of every renderer pipeline: the frame and step uniforms, the bindings,
// and the sampling functions (volume, transfer function, pre-integration table, light buffer).
// Each stage file is compiled as `common.wgsl` + the stage's own file(s); see gpu.rs.
// The formulas mirror renderer/src/cpu.rs function by function.

// Keep in sync with `FrameGpu` in renderer/src/gpu.rs (20 × vec4 = 320 bytes).
struct FrameU {
    idx_o: vec4<f32>,          // index-space position of focal-plane pixel coordinate (0, 0)
    idx_ax: vec4<f32>,         // index-space step per plane pixel in x
    idx_ay: vec4<f32>,         // index-space step per plane pixel in y (down)
    idx_az: vec4<f32>,         // index-space step per unit of view z
    box_lo: vec4<f32>,         // cropped box, index space
    box_hi: vec4<f32>,
    idx_per_world: vec4<f32>,  // gradients: index step per world unit
    basis_u: vec4<f32>,        // world-space right
    basis_w: vec4<f32>,        // world-space up
    basis_v: vec4<f32>,        // world-space towards the viewer
    light_dir: vec4<f32>,      // xyz view-space direction to the light, w = path scale (1/|l_z| or 1)
    radiance: vec4<f32>,       // rgb light colour × intensity × phase, w = ambient k_a
    background: vec4<f32>,     // rgb, w = ε_T
    delta: vec4<f32>,          // xy = light shift per slab (plane pixels), z = d, w = Δ (tissue step)
    cam: vec4<f32>,            // x = camera distance, y = 1 perspective / 0 orthographic, zw = W/2, H/2
    phong: vec4<f32>,          // diffuse, specular, shininess, unused
    dims: vec4<u32>,           // volume dims xyz, w = TF table size
    view: vec4<u32>,           // viewport width, height, light grid nx, ny
    grid0: vec4<i32>,          // light grid origin x0, y0 (plane pixels), unused, unused
    misc: vec4<f32>,           // x = travel sign (−1 front to back, +1 back to front), yzw unused
}

// Keep in sync with `StepGpu` in renderer/src/gpu.rs (6 × vec4 = 96 bytes, bound at 256-byte offsets).
struct StepU {
    z: vec4<f32>,          // x = light plane z, y = eye plane z
    frac: vec4<f32>,       // xy = fractional shear of the light plane, zw = of the eye plane
    frac_next: vec4<f32>,  // xy = fractional shear of the plane after the eye plane (paper SCS)
    off: vec4<i32>,        // xy = gather offset, z = 1-2-1 passes (≤ 2), w = flags
    buf: vec4<u32>,        // offsets (cells) of: source L', destination L, destination L', eye L
    buf2: vec4<u32>,       // x = eye L of the next plane (paper SCS); yz = raycast slab range
}

const FLAG_LIGHT: i32 = 1;      // run the light part for the grid cells
const FLAG_PROPAGATE: i32 = 2;  // L from the source L' (else L = 1)
const FLAG_ATTENUATE: i32 = 4;  // compute t (else t = 1: empty slab)
const FLAG_EYE: i32 = 8;        // composite the eye samples of the eye slab
const FLAG_EYE_NEXT: i32 = 16;  // paper SCS: lerp with the next plane's light
const FLAG_BLUR_ONLY: i32 = 32; // extra kernel passes: write only destination L'

const MAX_LATTICE: u32 = 18u;   // MAX_SUBSAMPLES + 2

@group(0) @binding(0) var<uniform> fr: FrameU;
// A storage buffer, not a uniform: lavapipe specialises (recompiles) shaders on the values of
// uniforms that steer loops, which made every dispatch with new step values compile anew.
@group(0) @binding(1) var<storage, read> st: StepU;
@group(0) @binding(2) var vol: texture_3d<f32>;
@group(0) @binding(3) var tf_tex: texture_2d<f32>;
@group(0) @binding(4) var pi_tex: texture_2d<f32>;
@group(0) @binding(5) var<storage, read_write> light: array<f32>;
@group(0) @binding(6) var<storage, read_write> acc: array<vec4<f32>>;

// Pipeline variants: the scene decides which exist.
override N_SUB: u32 = 0u;
override USE_PI: bool = false;
override PAPER: bool = false;
override FTB: bool = true;
override HAS_LIGHT: bool = true;
override PHONG: bool = false;

fn vox(p: vec3<i32>) -> f32 {
    let d = vec3<i32>(fr.dims.xyz);
    return textureLoad(vol, clamp(p, vec3<i32>(0), d - vec3<i32>(1)), 0).r;
}

// Cell-centred trilinear sample, clamped to the edge (cpu::CpuVolume::trilinear).
fn trilinear(p: vec3<f32>) -> f32 {
    let f0 = floor(p);
    let i = vec3<i32>(f0);
    let f = p - f0;
    let c00 = mix(vox(i), vox(i + vec3<i32>(1, 0, 0)), f.x);
    let c10 = mix(vox(i + vec3<i32>(0, 1, 0)), vox(i + vec3<i32>(1, 1, 0)), f.x);
    let c01 = mix(vox(i + vec3<i32>(0, 0, 1)), vox(i + vec3<i32>(1, 0, 1)), f.x);
    let c11 = mix(vox(i + vec3<i32>(0, 1, 1)), vox(i + vec3<i32>(1, 1, 1)), f.x);
    return mix(mix(c00, c10, f.y), mix(c01, c11, f.y), f.z);
}

// Scalar at index-space p, or −1 outside the cropped box (opacity 0 there).
fn sample_scalar(p: vec3<f32>) -> f32 {
    if (any(p < fr.box_lo.xyz) || any(p > fr.box_hi.xyz)) {
        return -1.0;
    }
    return trilinear(p);
}

// [r, g, b, τ] at s, linear between the K entries (TfTable::sample).
fn tf_sample(s: f32) -> vec4<f32> {
    let k = fr.dims.w;
    let x = clamp(s, 0.0, 1.0) * f32(k - 1u);
    let i = min(u32(floor(x)), k - 2u);
    let f = x - f32(i);
    let a = textureLoad(tf_tex, vec2<i32>(i32(i), 0), 0);
    let b = textureLoad(tf_tex, vec2<i32>(i32(i) + 1, 0), 0);
    return a + f * (b - a);
}

// Bilinear pre-integration lookup [r, g, b, ∫τ] (PreintegrationTable::lookup).
fn pi_lookup(sf: f32, sb: f32) -> vec4<f32> {
    let k = fr.dims.w;
    let x = clamp(sf, 0.0, 1.0) * f32(k - 1u);
    let y = clamp(sb, 0.0, 1.0) * f32(k - 1u);
    let i = i32(min(u32(floor(x)), k - 2u));
    let j = i32(min(u32(floor(y)), k - 2u));
    let fx = x - f32(i);
    let fy = y - f32(j);
    let a = textureLoad(pi_tex, vec2<i32>(i, j), 0);
    let b = textureLoad(pi_tex, vec2<i32>(i + 1, j), 0);
    let c = textureLoad(pi_tex, vec2<i32>(i, j + 1), 0);
    let d = textureLoad(pi_tex, vec2<i32>(i + 1, j + 1), 0);
    let top = a + fx * (b - a);
    let bot = c + fx * (d - c);
    return top + fy * (bot - top);
}

// α = 1 − e^(−od) without cancellation for small od; never pow(1 − α, Δ).
fn opacity(od: f32) -> f32 {
    if (od < 1e-3) {
        return od * (1.0 - 0.5 * od * (1.0 - od / 3.0));
    }
    return 1.0 - exp(-od);
}

fn index_pos(pp: vec2<f32>, z: f32) -> vec3<f32> {
    return fr.idx_o.xyz + pp.x * fr.idx_ax.xyz + pp.y * fr.idx_ay.xyz + z * fr.idx_az.xyz;
}

// Where the ray of pixel (px, py) meets plane z, in plane pixels (FramePlan::ray_pp).
fn ray_pp(px: u32, py: u32, z: f32) -> vec2<f32> {
    var s = 1.0;
    if (fr.cam.y > 0.5) {
        s = (fr.cam.x - z) / fr.cam.x;
    }
    let h = fr.cam.zw;
    return h + (vec2<f32>(f32(px), f32(py)) + vec2<f32>(0.5) - h) * s;
}

fn light_at(base: u32, x: i32, y: i32) -> f32 {
    let nx = i32(fr.view.z);
    let ny = i32(fr.view.w);
    if (x < 0 || y < 0 || x >= nx || y >= ny) {
        return 1.0;
    }
    return light[base + u32(y * nx + x)];
}

// Bilinear light read at continuous cell coordinate g, 1 outside the buffer (cpu::light_read).
fn light_read(base: u32, g: vec2<f32>) -> f32 {
    let g0 = floor(g);
    let f = g - g0;
    let x = i32(g0.x);
    let y = i32(g0.y);
    let a = light_at(base, x, y);
    let b = light_at(base, x + 1, y);
    let c = light_at(base, x, y + 1);
    let d = light_at(base, x + 1, y + 1);
    let top = a + f.x * (b - a);
    let bot = c + f.x * (d - c);
    return top + f.y * (bot - top);
}

// Continuous cell coordinate of plane-pixel point pp on a plane with fractional shear `frac`.
fn grid_coord(pp: vec2<f32>, frac: vec2<f32>) -> vec2<f32> {
    return pp - vec2<f32>(f32(fr.grid0.x), f32(fr.grid0.y)) - vec2<f32>(0.5) + frac;
}

// Premultiplied colour and optical depth of segment i from the lattice scalars (cpu::segment).
fn segment(s: ptr<function, array<f32, MAX_LATTICE>>, i: u32) -> vec4<f32> {
    let a = (*s)[i];
    if (a < 0.0) {
        return vec4<f32>(0.0);
    }
    if (USE_PI) {
        var b = (*s)[i + 1u];
        if (b < 0.0) {
            b = a;
        }
        // The table's s_f is the end nearer the viewer.
        if (FTB) {
            return pi_lookup(a, b);
        }
        return pi_lookup(b, a);
    }
    let e = tf_sample(a);
    let od = e.w * fr.delta.w;
    let al = opacity(od);
    return vec4<f32>(e.rgb * al, od);
}
