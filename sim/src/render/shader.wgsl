// The kitchen renderer: instanced unit meshes, object-space procedural textures, ambient + diffuse + specular.

struct Frame {
    view_proj: mat4x4<f32>,
    eye: vec4<f32>,
    light_dir: vec4<f32>,
    light_color: vec4<f32>,
    ambient: vec4<f32>,
};

struct Inst {
    // xyz translation, w frame index
    t: vec4<f32>,
    // rotation quaternion (x, y, z, w)
    q: vec4<f32>,
    // xyz scale, w texture id
    s: vec4<f32>,
    // rgb albedo, a texture repeats per metre
    color: vec4<f32>,
    // x specular, y shininess
    mat: vec4<f32>,
};

@group(0) @binding(0) var<storage, read> frames: array<Frame>;
@group(0) @binding(1) var<storage, read> insts: array<Inst>;

// One procedural texture = weights on a few cheap features of one value noise, so every texture costs the same
// per pixel and no per-texture branch runs (a software rasterizer runs every branch a vector of pixels takes).
struct Tex {
    // x noise frequency, y noise weight, z ring weight, w grout weight
    a: vec4<f32>,
    // x stripe frequency, y stripe weight, z checker weight, w speck weight
    b: vec4<f32>,
    // x base brightness
    c: vec4<f32>,
};
@group(0) @binding(2) var<storage, read> texs: array<Tex>;

// Everything the fragment stage needs travels as varyings: no storage reads per pixel.
struct VOut {
    @builtin(position) pos: vec4<f32>,
    @location(0) to_eye: vec3<f32>,
    @location(1) normal: vec3<f32>,
    @location(2) tex_pos: vec3<f32>,
    @location(3) @interpolate(flat) albedo_tex: vec4<f32>,
    @location(4) @interpolate(flat) light_dir_spec: vec4<f32>,
    @location(5) @interpolate(flat) light_color_shine: vec4<f32>,
    @location(6) @interpolate(flat) ambient: vec3<f32>,
    // the texture's weights (see TEX below): noise, rings, grout, stripes, checker, specks, base
    @location(7) @interpolate(flat) tex_a: vec4<f32>,
    @location(8) @interpolate(flat) tex_b: vec4<f32>,
    @location(9) @interpolate(flat) tex_base: f32,
};

fn rotate(q: vec4<f32>, v: vec3<f32>) -> vec3<f32> {
    let u = q.xyz;
    return v + 2.0 * cross(u, cross(u, v) + q.w * v);
}

@vertex
fn vs(@location(0) p: vec3<f32>, @location(1) n: vec3<f32>, @builtin(instance_index) ii: u32) -> VOut {
    let inst = insts[ii];
    let f = frames[u32(inst.t.w)];
    let local = p * inst.s.xyz;
    let world = inst.t.xyz + rotate(inst.q, local);
    var out: VOut;
    out.pos = f.view_proj * vec4<f32>(world, 1.0);
    out.to_eye = f.eye.xyz - world;
    out.normal = rotate(inst.q, n / inst.s.xyz);
    out.tex_pos = local * inst.color.a;
    out.albedo_tex = vec4<f32>(inst.color.rgb, inst.s.w);
    out.light_dir_spec = vec4<f32>(f.light_dir.xyz, inst.mat.x);
    out.light_color_shine = vec4<f32>(f.light_color.rgb, inst.mat.y);
    out.ambient = f.ambient.rgb;
    let tx = texs[min(u32(inst.s.w), 15u)];
    out.tex_a = tx.a;
    out.tex_b = tx.b;
    out.tex_base = tx.c.x;
    return out;
}

fn hash3(p: vec3<f32>) -> f32 {
    let q = fract(p * 0.3183099 + vec3<f32>(0.1, 0.2, 0.3));
    let r = q * 17.0;
    return fract(r.x * r.y * r.z * (r.x + r.y + r.z));
}

fn noise(p: vec3<f32>) -> f32 {
    let i = floor(p);
    let f = fract(p);
    let u = f * f * (3.0 - 2.0 * f);
    let a = mix(mix(hash3(i), hash3(i + vec3<f32>(1.0, 0.0, 0.0)), u.x),
                mix(hash3(i + vec3<f32>(0.0, 1.0, 0.0)), hash3(i + vec3<f32>(1.0, 1.0, 0.0)), u.x), u.y);
    let b = mix(mix(hash3(i + vec3<f32>(0.0, 0.0, 1.0)), hash3(i + vec3<f32>(1.0, 0.0, 1.0)), u.x),
                mix(hash3(i + vec3<f32>(0.0, 1.0, 1.0)), hash3(i + vec3<f32>(1.0, 1.0, 1.0)), u.x), u.y);
    return mix(a, b, u.z);
}

// Brightness factor of a procedural texture at an object-space point.
fn pattern(in: VOut) -> f32 {
    let p = in.tex_pos;
    let a = in.tex_a;
    let b = in.tex_b;
    let n = noise(p * a.x);
    let ring = smoothstep(0.2, 0.8, fract(length(p.xy) * 6.0 + n * 2.0));
    let g = abs(fract(p) - 0.5);
    let grout = step(0.46, max(max(g.x, g.y), g.z));
    let stripe = sin(p.x * b.x + n * 6.0);
    let checker = f32((i32(floor(p.x)) + i32(floor(p.y)) + i32(floor(p.z))) & 1);
    let speck = step(0.72, n);
    return in.tex_base + a.y * n + a.z * ring - a.w * grout + b.y * stripe + b.z * checker + b.w * speck;
}

@fragment
fn fs(in: VOut) -> @location(0) vec4<f32> {
    let albedo = in.albedo_tex.rgb * pattern(in);
    var n = normalize(in.normal);
    let v = normalize(in.to_eye);
    if (dot(n, v) < 0.0) { n = -n; }
    let l = -in.light_dir_spec.xyz;
    let diffuse = max(dot(n, l), 0.0);
    let h = normalize(l + v);
    // Blinn-Phong lobe with Schlick's rational stand-in for pow(x, shininess): one division, no exp/log
    let x = max(dot(n, h), 0.0);
    let s = in.light_color_shine.w;
    let spec = x / (s - s * x + x + 1e-4) * in.light_dir_spec.w * step(0.0, diffuse);
    let c = albedo * (in.ambient + diffuse * in.light_color_shine.rgb) + spec * in.light_color_shine.rgb;
    return vec4<f32>(clamp(c, vec3<f32>(0.0), vec3<f32>(1.0)), 1.0);
}
