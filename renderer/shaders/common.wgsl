// Shared declarations of every renderer pipeline: the frame and step uniforms, the bindings,
// and the sampling functions (volume, transfer function, pre-integration table).
// Each stage file is compiled as `common.wgsl` + the stage's own file(s); see gpu.rs.
// The formulas mirror renderer/src/reference.rs function by function.

// One light of the pass. Keep in sync with `LightGpu` in renderer/src/gpu.rs (4 × vec4 = 64 bytes).
struct LightU {
    dir: vec4<f32>,       // xyz view-space direction to the light, w = path scale (1/|l_z| or 1)
    radiance: vec4<f32>,  // rgb light colour × intensity × phase, w unused
    delta: vec4<f32>,     // xy = light shift per slab (cells), zw = plane-pixel corner of cell (0, 0)
    grid: vec4<i32>,      // x = plane pixels per cell, y unused, zw = light grid size nx, ny
}

// Keep in sync with `FrameGpu` in renderer/src/gpu.rs (16 × vec4 + 4 lights = 512 bytes).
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
    shade: vec4<f32>,          // x = ambient term of this pass (k_a, or 0 in a second pass), y = 1 − k_a, z = ε_T, w = travel sign (−1 front to back)
    lattice: vec4<f32>,        // x = d, y = Δ (tissue step), zw unused
    cam: vec4<f32>,            // x = camera distance, y = 1 perspective / 0 orthographic, zw = W/2, H/2
    phong: vec4<f32>,          // diffuse, specular, shininess, unused
    dims: vec4<u32>,           // volume dims xyz, w = TF table size
    view: vec4<u32>,           // viewport width, height, lights of this pass, first accumulator entry of this pass
    lights: array<LightU, 4>,  // MAX_LIGHTS
}

// Keep in sync with `StepGpu` in renderer/src/gpu.rs (13 × vec4 = 208 bytes, bound at 256-byte offsets).
struct StepU {
    z: vec4<f32>,                   // x = light plane z, y = eye plane z
    frac: vec4<f32>,                // xy = fractional shear of the light plane (this dispatch's light)
    off: vec4<i32>,                 // xy = gather offset, z = 1-2-1 passes (≤ 2), w = flags
    buf: vec4<u32>,                 // offsets (values) of: source L', destination L, destination L'; w = this dispatch's light
    eye_frac: array<vec4<f32>, 4>,  // per light: xy = fractional shear of the eye plane, zw = of the plane after it (paper SCS)
    eye_buf: array<vec4<u32>, 4>,   // per light: x = offset of the eye plane's L, y = of the next plane's (paper SCS)
    range: vec4<u32>,               // yz = raycast slab range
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
override N_LIGHTS: u32 = 1u;    // lights of the pass (0: ambient only)
override CH: u32 = 1u;          // values per light-buffer cell: 1 scalar, 3 RGB
override OWN_EXT: bool = false; // the light's extinction is the TF's own (TF row 1, PI rows K..2K)
override PHONG: bool = false;

fn vox(p: vec3<i32>) -> f32 {
    let d = vec3<i32>(fr.dims.xyz);
    return textureLoad(vol, clamp(p, vec3<i32>(0), d - vec3<i32>(1)), 0).r;
}

// Cell-centred trilinear sample, clamped to the edge (reference::CpuVolume::trilinear).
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

// Row `row` of the TF texture at s, linear between the K entries (TfTable::sample: row 0 is
// [r, g, b, τ]; row 1 the light's [τ_r, τ_g, τ_b, 0], TfTable::sample_light).
fn tf_row(s: f32, row: i32) -> vec4<f32> {
    let k = fr.dims.w;
    let x = clamp(s, 0.0, 1.0) * f32(k - 1u);
    let i = min(u32(floor(x)), k - 2u);
    let f = x - f32(i);
    let a = textureLoad(tf_tex, vec2<i32>(i32(i), row), 0);
    let b = textureLoad(tf_tex, vec2<i32>(i32(i) + 1, row), 0);
    return a + f * (b - a);
}

fn tf_sample(s: f32) -> vec4<f32> {
    return tf_row(s, 0);
}

// Bilinear pre-integration lookup (PreintegrationTable::lookup): rows 0..K hold [r, g, b, ∫τ],
// rows K..2K (chromatic extinction) the light's [∫τ_r, ∫τ_g, ∫τ_b, 0]; `row0` picks the plane.
fn pi_plane(sf: f32, sb: f32, row0: i32) -> vec4<f32> {
    let k = fr.dims.w;
    let x = clamp(sf, 0.0, 1.0) * f32(k - 1u);
    let y = clamp(sb, 0.0, 1.0) * f32(k - 1u);
    let i = i32(min(u32(floor(x)), k - 2u));
    let j = i32(min(u32(floor(y)), k - 2u));
    let fx = x - f32(i);
    let fy = y - f32(j);
    let a = textureLoad(pi_tex, vec2<i32>(i, row0 + j), 0);
    let b = textureLoad(pi_tex, vec2<i32>(i + 1, row0 + j), 0);
    let c = textureLoad(pi_tex, vec2<i32>(i, row0 + j + 1), 0);
    let d = textureLoad(pi_tex, vec2<i32>(i + 1, row0 + j + 1), 0);
    let top = a + fx * (b - a);
    let bot = c + fx * (d - c);
    return top + fy * (bot - top);
}

fn pi_lookup(sf: f32, sb: f32) -> vec4<f32> {
    return pi_plane(sf, sb, 0);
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

// Lattice scalars a slab samples: its N_SUB + 1 segments' front ends, and with pre-integration
// the last segment's back end as well.
fn lattice_count() -> u32 {
    if (USE_PI) {
        return N_SUB + 2u;
    }
    return N_SUB + 1u;
}

// The scalars of segment i as the tables take them: (s_f, s_b), s_f the end nearer the viewer
// (s_b = s_f without pre-integration); x < 0 outside the box.
fn segment_ends(s: ptr<function, array<f32, MAX_LATTICE>>, i: u32) -> vec2<f32> {
    let a = (*s)[i];
    var b = a;
    if (USE_PI) {
        b = (*s)[i + 1u];
        if (b < 0.0) {
            b = a;
        }
    }
    if (FTB || !USE_PI) {
        return vec2<f32>(a, b);
    }
    return vec2<f32>(b, a);
}

// Premultiplied colour and optical depth of segment i from the lattice scalars (reference::segment).
fn segment(s: ptr<function, array<f32, MAX_LATTICE>>, i: u32) -> vec4<f32> {
    if ((*s)[i] < 0.0) {
        return vec4<f32>(0.0);
    }
    let e = segment_ends(s, i);
    if (USE_PI) {
        return pi_lookup(e.x, e.y);
    }
    let t = tf_sample(e.x);
    let od = t.w * fr.lattice.y;
    let al = opacity(od);
    return vec4<f32>(t.rgb * al, od);
}
