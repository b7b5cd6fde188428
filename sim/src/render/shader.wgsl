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

fn fbm(p: vec3<f32>) -> f32 {
    return 0.5 * noise(p) + 0.3 * noise(p * 2.03) + 0.2 * noise(p * 4.01);
}

// Brightness factor of a procedural texture at an object-space point.
fn pattern(id: u32, p: vec3<f32>) -> f32 {
    switch id {
        case 1u: { // wood: rings with a little noise
            let r = length(p.xy) * 6.0 + fbm(p * 2.0) * 2.0;
            return 0.75 + 0.3 * smoothstep(0.2, 0.8, fract(r));
        }
        case 2u: { return 0.7 + 0.5 * fbm(p * 1.5); } // stone
        case 3u: { return 0.85 + 0.25 * noise(vec3<f32>(p.x * 40.0, p.y * 0.5, p.z * 0.5)); } // brushed metal
        case 4u: { // tile: grout lines
            let g = abs(fract(p) - 0.5);
            let line = step(0.46, max(max(g.x, g.y), g.z) * f32(min(min(g.x, g.y), g.z) < 0.46));
            return 1.0 - 0.45 * line;
        }
        case 5u: { // checker
            let c = (i32(floor(p.x)) + i32(floor(p.y)) + i32(floor(p.z))) & 1;
            return select(0.7, 1.1, c == 0);
        }
        case 6u: { return 0.8 + 0.3 * sin(p.x * 3.0 + fbm(p * 1.2) * 6.0); } // marble
        case 7u: { // fabric: weave
            let w = sin(p.x * 30.0) * sin(p.y * 30.0 + p.z * 30.0);
            return 0.85 + 0.15 * w;
        }
        case 8u: { return 0.92 + 0.12 * noise(p * 8.0); } // plaster
        case 9u: { return 0.8 + 0.4 * step(0.72, noise(p * 6.0)); } // granite speckles
        case 10u: { return select(0.75, 1.05, fract(p.x + p.z) < 0.5); } // stripes
        default: { return 1.0; }
    }
}

@fragment
fn fs(in: VOut) -> @location(0) vec4<f32> {
    let albedo = in.albedo_tex.rgb * pattern(u32(in.albedo_tex.w), in.tex_pos);
    var n = normalize(in.normal);
    let v = normalize(in.to_eye);
    if (dot(n, v) < 0.0) { n = -n; }
    let l = -in.light_dir_spec.xyz;
    let diffuse = max(dot(n, l), 0.0);
    let h = normalize(l + v);
    let spec = pow(max(dot(n, h), 0.0), in.light_color_shine.w) * in.light_dir_spec.w * step(0.0, diffuse);
    let c = albedo * (in.ambient + diffuse * in.light_color_shine.rgb) + spec * in.light_color_shine.rgb;
    return vec4<f32>(clamp(c, vec3<f32>(0.0), vec3<f32>(1.0)), 1.0);
}
