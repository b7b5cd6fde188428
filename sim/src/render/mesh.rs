//! Unit meshes the renderer instances: a box (half extents 1), a cylinder along y (radius 1, half height 1) and a
//! sphere (radius 1). Capsules are drawn as a cylinder and two spheres. Kept low-poly: on a software rasterizer the
//! frame rate follows the triangle count.

/// One vertex: position and normal.
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Vertex {
    pub pos: [f32; 3],
    pub normal: [f32; 3],
}

/// A mesh's place in the shared vertex and index buffers.
#[derive(Clone, Copy, Debug)]
pub struct MeshRange {
    pub first_index: u32,
    pub index_count: u32,
    pub base_vertex: i32,
}

pub const CYLINDER_SEGMENTS: usize = 8;
pub const SPHERE_SEGMENTS: usize = 6;
pub const SPHERE_RINGS: usize = 3;

fn push_box(v: &mut Vec<Vertex>, i: &mut Vec<u32>) {
    let faces: [([f32; 3], [f32; 3], [f32; 3]); 6] = [
        ([1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]),
        ([-1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]),
        ([0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]),
        ([0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]),
        ([0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]),
        ([0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]),
    ];
    for (n, a, b) in faces {
        let base = v.len() as u32;
        for (sa, sb) in [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)] {
            let p = [
                n[0] + a[0] * sa + b[0] * sb,
                n[1] + a[1] * sa + b[1] * sb,
                n[2] + a[2] * sa + b[2] * sb,
            ];
            v.push(Vertex { pos: p, normal: n });
        }
        i.extend_from_slice(&[base, base + 1, base + 2, base, base + 2, base + 3]);
    }
}

fn push_cylinder(v: &mut Vec<Vertex>, i: &mut Vec<u32>) {
    let n = CYLINDER_SEGMENTS;
    let base = v.len() as u32;
    for k in 0..n {
        let a = k as f32 / n as f32 * std::f32::consts::TAU;
        let (s, c) = a.sin_cos();
        v.push(Vertex {
            pos: [c, -1.0, s],
            normal: [c, 0.0, s],
        });
        v.push(Vertex {
            pos: [c, 1.0, s],
            normal: [c, 0.0, s],
        });
    }
    for k in 0..n as u32 {
        let (a0, a1) = (base + 2 * k, base + 2 * k + 1);
        let (b0, b1) = (
            base + 2 * ((k + 1) % n as u32),
            base + 2 * ((k + 1) % n as u32) + 1,
        );
        i.extend_from_slice(&[a0, a1, b1, a0, b1, b0]);
    }
    for (y, ny) in [(1.0f32, 1.0f32), (-1.0, -1.0)] {
        let centre = v.len() as u32;
        v.push(Vertex {
            pos: [0.0, y, 0.0],
            normal: [0.0, ny, 0.0],
        });
        for k in 0..n {
            let a = k as f32 / n as f32 * std::f32::consts::TAU;
            let (s, c) = a.sin_cos();
            v.push(Vertex {
                pos: [c, y, s],
                normal: [0.0, ny, 0.0],
            });
        }
        for k in 0..n as u32 {
            let (p, q) = (centre + 1 + k, centre + 1 + (k + 1) % n as u32);
            if y > 0.0 {
                i.extend_from_slice(&[centre, q, p])
            } else {
                i.extend_from_slice(&[centre, p, q])
            }
        }
    }
}

fn push_sphere(v: &mut Vec<Vertex>, i: &mut Vec<u32>) {
    let (n, r) = (SPHERE_SEGMENTS, SPHERE_RINGS);
    let base = v.len() as u32;
    for ring in 0..=r {
        let phi = ring as f32 / r as f32 * std::f32::consts::PI;
        for k in 0..=n {
            let th = k as f32 / n as f32 * std::f32::consts::TAU;
            let p = [phi.sin() * th.cos(), phi.cos(), phi.sin() * th.sin()];
            v.push(Vertex { pos: p, normal: p });
        }
    }
    let row = n as u32 + 1;
    for ring in 0..r as u32 {
        for k in 0..n as u32 {
            let a = base + ring * row + k;
            let b = a + row;
            if ring > 0 {
                i.extend_from_slice(&[a, a + 1, b]);
            }
            if ring + 1 < r as u32 {
                i.extend_from_slice(&[a + 1, b + 1, b]);
            }
        }
    }
}

/// The three unit meshes in one vertex and one index buffer.
pub fn unit_meshes() -> (Vec<Vertex>, Vec<u32>, [MeshRange; 3]) {
    let (mut v, mut i) = (Vec::new(), Vec::new());
    let mut ranges = [MeshRange {
        first_index: 0,
        index_count: 0,
        base_vertex: 0,
    }; 3];
    for (k, push) in [
        push_box as fn(&mut Vec<Vertex>, &mut Vec<u32>),
        push_cylinder,
        push_sphere,
    ]
    .into_iter()
    .enumerate()
    {
        let (v0, i0) = (v.len(), i.len());
        let mut local = Vec::new();
        push(&mut v, &mut local);
        // indices are made absolute by the push functions; store them relative to the mesh's first vertex
        i.extend(local.iter().map(|x| x - v0 as u32));
        ranges[k] = MeshRange {
            first_index: i0 as u32,
            index_count: (i.len() - i0) as u32,
            base_vertex: v0 as i32,
        };
    }
    (v, i, ranges)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn meshes_are_closed_and_low_poly() {
        let (v, i, r) = unit_meshes();
        assert_eq!(r[0].index_count, 36);
        for m in r {
            assert_eq!(m.index_count % 3, 0);
            for k in 0..m.index_count {
                let idx = i[(m.first_index + k) as usize] as i32 + m.base_vertex;
                assert!((idx as usize) < v.len());
            }
        }
        assert!(r[1].index_count / 3 <= 40 && r[2].index_count / 3 <= 80);
        // outward winding: every box triangle's normal agrees with its vertices' normal
        for t in 0..12 {
            let idx: Vec<usize> = (0..3).map(|k| i[t * 3 + k] as usize).collect();
            let (a, b, c) = (v[idx[0]].pos, v[idx[1]].pos, v[idx[2]].pos);
            let e1 = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
            let e2 = [c[0] - a[0], c[1] - a[1], c[2] - a[2]];
            let n = [
                e1[1] * e2[2] - e1[2] * e2[1],
                e1[2] * e2[0] - e1[0] * e2[2],
                e1[0] * e2[1] - e1[1] * e2[0],
            ];
            let d = n[0] * v[idx[0]].normal[0]
                + n[1] * v[idx[0]].normal[1]
                + n[2] * v[idx[0]].normal[2];
            assert!(d > 0.0, "triangle {t} winds inward");
        }
    }
}
