//! The wgpu renderer: offscreen render-to-texture of many frames per submission (tiles of one atlas, one viewport
//! each), one copy and one readback per submission, RGB8 frames out. Two slots of targets let batch k+1 be set up
//! while batch k is read back. Per frame, parts outside the camera's frustum are left out and the rest drawn front
//! to back, so the depth test rejects hidden pixels before they are shaded; the fragment shader has no
//! per-texture branches (see `shader.wgsl`). Works on real GPUs and on Mesa's software drivers (lavapipe Vulkan,
//! llvmpipe GL); with neither, it fails with a message naming what to install.
//!
//! On the software driver one renderer keeps about 1.3 of 2 cores busy (its setup and rasterizer threads take
//! turns), so a worker gets the rest by running one renderer per job slot.

use super::mesh::{MeshRange, unit_meshes};
use super::visual::VisualParams;
use crate::scene::{SceneDescription, Shape};
use wgpu::util::DeviceExt;

#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    #[error(
        "no graphics adapter: install a GPU driver, or Mesa's software Vulkan driver (Debian/Ubuntu: `apt-get install mesa-vulkan-drivers`), or set WGPU_BACKEND=gl with llvmpipe ({0})"
    )]
    NoAdapter(String),
    #[error("graphics device: {0}")]
    Device(String),
    #[error("bad render configuration: {0}")]
    Config(String),
    #[error("readback failed: {0}")]
    Readback(String),
}

/// A pinhole camera in the world frame (z up).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Camera {
    pub eye: [f32; 3],
    pub target: [f32; 3],
    pub fov_y_deg: f32,
}

impl Camera {
    /// Where a world point lands in a square frame of `size` pixels from this camera (x right, y down, pixel
    /// centres at .5), and its distance along the view axis; `None` behind the camera.
    pub fn project(&self, p: [f32; 3], size: f32) -> Option<([f32; 2], f32)> {
        let vp = mat_mul(
            perspective(self.fov_y_deg.to_radians(), 1.0, 0.05, 20.0),
            look_at(self.eye, self.target),
        );
        let clip: Vec<f32> = (0..4)
            .map(|r| vp[0][r] * p[0] + vp[1][r] * p[1] + vp[2][r] * p[2] + vp[3][r])
            .collect();
        (clip[3] > 1e-6).then(|| {
            let (x, y) = (clip[0] / clip[3], clip[1] / clip[3]);
            ([(x + 1.0) * size / 2.0, (1.0 - y) * size / 2.0], clip[3])
        })
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct RenderConfig {
    pub width: u32,
    pub height: u32,
    pub cameras: Vec<Camera>,
    /// Frames drawn per submission (tiles of the atlas).
    pub batch: usize,
}

/// One frame to draw: a scene, its look, and which camera.
pub struct FrameRequest<'a> {
    pub scene: &'a SceneDescription,
    pub visual: &'a VisualParams,
    pub camera: usize,
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct FrameGpu {
    view_proj: [[f32; 4]; 4],
    eye: [f32; 4],
    light_dir: [f32; 4],
    light_color: [f32; 4],
    ambient: [f32; 4],
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct InstGpu {
    t: [f32; 4],
    q: [f32; 4],
    s: [f32; 4],
    color: [f32; 4],
    mat: [f32; 4],
}

const MAX_INSTANCES: usize = 1 << 16;

pub struct Renderer {
    cfg: RenderConfig,
    device: wgpu::Device,
    queue: wgpu::Queue,
    pipeline: wgpu::RenderPipeline,
    vertex_buf: wgpu::Buffer,
    index_buf: wgpu::Buffer,
    meshes: [MeshRange; 3],
    /// Two sets of targets: batch k+1 is set up while batch k is still being rasterized.
    slots: [Slot; 2],
    cols: u32,
    padded_row: u32,
    adapter: String,
    // per-submission scratch, reused
    frames: Vec<FrameGpu>,
    insts: [Vec<InstGpu>; 3],
    all: Vec<InstGpu>,
}

/// What one batch in flight owns: its inputs, its atlas and depth targets, and its readback buffer.
struct Slot {
    frames_buf: wgpu::Buffer,
    insts_buf: wgpu::Buffer,
    bind_group: wgpu::BindGroup,
    color: wgpu::Texture,
    color_view: wgpu::TextureView,
    depth_view: wgpu::TextureView,
    readback: wgpu::Buffer,
}

impl Slot {
    fn new(
        device: &wgpu::Device,
        layout: &wgpu::BindGroupLayout,
        texs_buf: &wgpu::Buffer,
        size: wgpu::Extent3d,
        padded_row: u32,
    ) -> Slot {
        let frames_buf = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("frames"),
            size: (256 * std::mem::size_of::<FrameGpu>()) as u64,
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let insts_buf = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("instances"),
            size: (MAX_INSTANCES * std::mem::size_of::<InstGpu>()) as u64,
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        fn entry(binding: u32, buf: &wgpu::Buffer) -> wgpu::BindGroupEntry<'_> {
            wgpu::BindGroupEntry {
                binding,
                resource: buf.as_entire_binding(),
            }
        }
        let bind_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: None,
            layout,
            entries: &[
                entry(0, &frames_buf),
                entry(1, &insts_buf),
                entry(2, texs_buf),
            ],
        });
        let target = |label, format, usage| {
            device.create_texture(&wgpu::TextureDescriptor {
                label: Some(label),
                size,
                mip_level_count: 1,
                sample_count: 1,
                dimension: wgpu::TextureDimension::D2,
                format,
                usage,
                view_formats: &[],
            })
        };
        let color = target(
            "atlas",
            wgpu::TextureFormat::Rgba8Unorm,
            wgpu::TextureUsages::RENDER_ATTACHMENT | wgpu::TextureUsages::COPY_SRC,
        );
        let depth = target(
            "depth",
            wgpu::TextureFormat::Depth32Float,
            wgpu::TextureUsages::RENDER_ATTACHMENT,
        );
        let readback = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size: (padded_row * size.height) as u64,
            usage: wgpu::BufferUsages::COPY_DST | wgpu::BufferUsages::MAP_READ,
            mapped_at_creation: false,
        });
        Slot {
            color_view: color.create_view(&Default::default()),
            depth_view: depth.create_view(&Default::default()),
            frames_buf,
            insts_buf,
            bind_group,
            color,
            readback,
        }
    }
}

/// The six planes of a view-projection's frustum (wgpu clip space, depth 0..1), normalised.
struct Frustum([[f32; 4]; 6]);

impl Frustum {
    fn from_view_proj(vp: &[[f32; 4]; 4]) -> Frustum {
        let row = |r: usize| [vp[0][r], vp[1][r], vp[2][r], vp[3][r]];
        let (r0, r1, r2, r3) = (row(0), row(1), row(2), row(3));
        let add = |a: [f32; 4], b: [f32; 4], k: f32| {
            let p = [
                a[0] + k * b[0],
                a[1] + k * b[1],
                a[2] + k * b[2],
                a[3] + k * b[3],
            ];
            let n = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt().max(1e-12);
            [p[0] / n, p[1] / n, p[2] / n, p[3] / n]
        };
        Frustum([
            add(r3, r0, 1.0),
            add(r3, r0, -1.0),
            add(r3, r1, 1.0),
            add(r3, r1, -1.0),
            add(r2, r2, 0.0),
            add(r3, r2, -1.0),
        ])
    }

    /// False when a sphere lies wholly outside one of the planes.
    fn may_see(&self, c: [f32; 3], radius: f32) -> bool {
        self.0
            .iter()
            .all(|p| p[0] * c[0] + p[1] * c[1] + p[2] * c[2] + p[3] >= -radius)
    }
}

fn look_at(eye: [f32; 3], target: [f32; 3]) -> [[f32; 4]; 4] {
    let f = super::visual::normalize([target[0] - eye[0], target[1] - eye[1], target[2] - eye[2]]);
    let up = if f[2].abs() > 0.99 {
        [0.0, 1.0, 0.0]
    } else {
        [0.0, 0.0, 1.0]
    };
    let s = super::visual::normalize(cross(f, up));
    let u = cross(s, f);
    let d = |a: [f32; 3], b: [f32; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    // column-major
    [
        [s[0], u[0], -f[0], 0.0],
        [s[1], u[1], -f[1], 0.0],
        [s[2], u[2], -f[2], 0.0],
        [-d(s, eye), -d(u, eye), d(f, eye), 1.0],
    ]
}

fn cross(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

fn perspective(fov_y: f32, aspect: f32, near: f32, far: f32) -> [[f32; 4]; 4] {
    let f = 1.0 / (fov_y / 2.0).tan();
    // wgpu clip space: depth 0..1
    [
        [f / aspect, 0.0, 0.0, 0.0],
        [0.0, f, 0.0, 0.0],
        [0.0, 0.0, far / (near - far), -1.0],
        [0.0, 0.0, near * far / (near - far), 0.0],
    ]
}

fn mat_mul(a: [[f32; 4]; 4], b: [[f32; 4]; 4]) -> [[f32; 4]; 4] {
    let mut out = [[0.0; 4]; 4];
    for (c, col) in out.iter_mut().enumerate() {
        for (r, v) in col.iter_mut().enumerate() {
            *v = (0..4).map(|k| a[k][r] * b[c][k]).sum();
        }
    }
    out
}

fn rotate(q: [f32; 4], v: [f32; 3]) -> [f32; 3] {
    let u = [q[0], q[1], q[2]];
    let c1 = cross(u, v);
    let t = [
        c1[0] + q[3] * v[0],
        c1[1] + q[3] * v[1],
        c1[2] + q[3] * v[2],
    ];
    let c2 = cross(u, t);
    [v[0] + 2.0 * c2[0], v[1] + 2.0 * c2[1], v[2] + 2.0 * c2[2]]
}

impl Renderer {
    pub fn new(cfg: RenderConfig) -> Result<Renderer, RenderError> {
        if cfg.width == 0 || cfg.height == 0 || cfg.width > 1024 || cfg.height > 1024 {
            return Err(RenderError::Config(format!(
                "resolution {}x{} must be within 1..=1024",
                cfg.width, cfg.height
            )));
        }
        if cfg.cameras.is_empty() {
            return Err(RenderError::Config("at least one camera".into()));
        }
        let batch = cfg.batch.clamp(1, 256);
        let instance =
            wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
        let adapter = pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
            power_preference: wgpu::PowerPreference::HighPerformance,
            force_fallback_adapter: false,
            compatible_surface: None,
            ..Default::default()
        }))
        .map_err(|e| RenderError::NoAdapter(e.to_string()))?;
        let info = adapter.get_info();
        let adapter_name = format!("{} ({:?}, {:?})", info.name, info.backend, info.device_type);
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("cacti-render"),
            required_limits: wgpu::Limits::downlevel_defaults().using_resolution(adapter.limits()),
            ..Default::default()
        }))
        .map_err(|e| RenderError::Device(e.to_string()))?;
        let max_dim = device.limits().max_texture_dimension_2d;
        let cols = (batch as f32).sqrt().ceil() as u32;
        let rows = (batch as u32).div_ceil(cols);
        if cols * cfg.width > max_dim || rows * cfg.height > max_dim {
            return Err(RenderError::Config(format!(
                "batch {batch} at {}x{} exceeds the {max_dim} px texture limit",
                cfg.width, cfg.height
            )));
        }
        let shader = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("kitchen"),
            source: wgpu::ShaderSource::Wgsl(include_str!("shader.wgsl").into()),
        });
        let (verts, idx, meshes) = unit_meshes();
        let vertex_buf = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("vertices"),
            contents: bytemuck::cast_slice(&verts),
            usage: wgpu::BufferUsages::VERTEX,
        });
        let index_buf = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("indices"),
            contents: bytemuck::cast_slice(&idx),
            usage: wgpu::BufferUsages::INDEX,
        });
        let table: Vec<[[f32; 4]; 3]> = (0..16)
            .map(|i| {
                super::visual::TEXTURES
                    .get(i)
                    .map_or(super::visual::Texture::Plain.weights(), |t| t.weights())
            })
            .collect();
        let texs_buf = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("textures"),
            contents: bytemuck::cast_slice(&table),
            usage: wgpu::BufferUsages::STORAGE,
        });
        let storage = |binding| wgpu::BindGroupLayoutEntry {
            binding,
            visibility: wgpu::ShaderStages::VERTEX,
            ty: wgpu::BindingType::Buffer {
                ty: wgpu::BufferBindingType::Storage { read_only: true },
                has_dynamic_offset: false,
                min_binding_size: None,
            },
            count: None,
        };
        let bgl = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: None,
            entries: &[storage(0), storage(1), storage(2)],
        });
        let layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: None,
            bind_group_layouts: &[Some(&bgl)],
            immediate_size: 0,
        });
        let vb = wgpu::VertexBufferLayout {
            array_stride: std::mem::size_of::<super::mesh::Vertex>() as u64,
            step_mode: wgpu::VertexStepMode::Vertex,
            attributes: &wgpu::vertex_attr_array![0 => Float32x3, 1 => Float32x3],
        };
        let pipeline = device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
            label: Some("kitchen"),
            layout: Some(&layout),
            vertex: wgpu::VertexState {
                module: &shader,
                entry_point: Some("vs"),
                compilation_options: Default::default(),
                buffers: &[Some(vb)],
            },
            // every mesh is closed and wound counter-clockwise seen from outside: back faces are never visible
            primitive: wgpu::PrimitiveState {
                cull_mode: Some(wgpu::Face::Back),
                front_face: wgpu::FrontFace::Ccw,
                ..Default::default()
            },
            depth_stencil: Some(wgpu::DepthStencilState {
                format: wgpu::TextureFormat::Depth32Float,
                depth_write_enabled: Some(true),
                depth_compare: Some(wgpu::CompareFunction::Less),
                stencil: Default::default(),
                bias: Default::default(),
            }),
            multisample: Default::default(),
            fragment: Some(wgpu::FragmentState {
                module: &shader,
                entry_point: Some("fs"),
                compilation_options: Default::default(),
                targets: &[Some(wgpu::ColorTargetState {
                    format: wgpu::TextureFormat::Rgba8Unorm,
                    blend: None,
                    write_mask: wgpu::ColorWrites::ALL,
                })],
            }),
            multiview_mask: None,
            cache: None,
        });
        let size = wgpu::Extent3d {
            width: cols * cfg.width,
            height: rows * cfg.height,
            depth_or_array_layers: 1,
        };
        let padded_row = (size.width * 4).div_ceil(256) * 256;
        let slots = [0, 1].map(|_| Slot::new(&device, &bgl, &texs_buf, size, padded_row));
        Ok(Renderer {
            cfg: RenderConfig { batch, ..cfg },
            device,
            queue,
            pipeline,
            vertex_buf,
            index_buf,
            meshes,
            slots,
            cols,
            padded_row,
            adapter: adapter_name,
            frames: Vec::new(),
            insts: [Vec::new(), Vec::new(), Vec::new()],
            all: Vec::new(),
        })
    }

    /// Name, backend and type of the adapter in use, e.g. `llvmpipe (LLVM 15.0.6, 256 bits) (Vulkan, Cpu)`.
    pub fn adapter(&self) -> &str {
        &self.adapter
    }

    pub fn config(&self) -> &RenderConfig {
        &self.cfg
    }

    /// Point the cameras elsewhere (a rig's island camera follows the layout): frames requested from now on see
    /// from these; those already requested keep the views they were requested with.
    pub fn set_cameras(&mut self, cameras: Vec<Camera>) -> Result<(), RenderError> {
        if cameras.is_empty() {
            return Err(RenderError::Config("at least one camera".into()));
        }
        self.cfg.cameras = cameras;
        Ok(())
    }

    /// Bytes of one RGB frame.
    pub fn frame_bytes(&self) -> usize {
        (self.cfg.width * self.cfg.height * 3) as usize
    }

    fn push_frame(&mut self, f: &FrameRequest, index: u32) -> Result<(), RenderError> {
        let cam = self
            .cfg
            .cameras
            .get(f.camera)
            .ok_or_else(|| RenderError::Config(format!("no camera {}", f.camera)))?;
        let j = f.visual.camera_jitter;
        let eye = [cam.eye[0] + j[0], cam.eye[1] + j[1], cam.eye[2] + j[2]];
        let target = [
            cam.target[0] + j[0] * 0.5,
            cam.target[1] + j[1] * 0.5,
            cam.target[2] + j[2] * 0.5,
        ];
        let aspect = self.cfg.width as f32 / self.cfg.height as f32;
        let vp = mat_mul(
            perspective(cam.fov_y_deg.to_radians(), aspect, 0.05, 20.0),
            look_at(eye, target),
        );
        let v = f.visual;
        self.frames.push(FrameGpu {
            view_proj: vp,
            eye: [eye[0], eye[1], eye[2], 1.0],
            light_dir: [v.light_dir[0], v.light_dir[1], v.light_dir[2], 0.0],
            light_color: [v.light_color[0], v.light_color[1], v.light_color[2], 1.0],
            ambient: [v.ambient[0], v.ambient[1], v.ambient[2], 1.0],
        });
        let starts = [
            self.insts[0].len(),
            self.insts[1].len(),
            self.insts[2].len(),
        ];
        let frustum = Frustum::from_view_proj(&vp);
        for part in &f.scene.parts {
            // parts wholly outside the view cost vertex work and nothing else: leave them out
            let radius = match part.shape {
                Shape::Box { half_extents: h } => (h[0] * h[0] + h[1] * h[1] + h[2] * h[2]).sqrt(),
                Shape::Cylinder {
                    radius: r,
                    half_height: hh,
                } => (r * r + hh * hh).sqrt(),
                Shape::Capsule {
                    radius: r,
                    half_height: hh,
                } => r + hh,
            };
            if !frustum.may_see(part.pose.translation, radius) {
                continue;
            }
            let s = v
                .surfaces
                .get(part.material.id() as usize)
                .copied()
                .unwrap_or(v.surfaces[0]);
            let t = part.pose.translation;
            let q = part.pose.rotation;
            let base = InstGpu {
                t: [t[0], t[1], t[2], index as f32],
                q,
                s: [1.0, 1.0, 1.0, s.texture as u32 as f32],
                color: [s.color[0], s.color[1], s.color[2], s.texture_scale],
                mat: [s.specular, s.shininess, 0.0, 0.0],
            };
            match part.shape {
                Shape::Box { half_extents: h } => self.insts[0].push(InstGpu {
                    s: [h[0], h[1], h[2], base.s[3]],
                    ..base
                }),
                Shape::Cylinder {
                    radius: r,
                    half_height: hh,
                } => self.insts[1].push(InstGpu {
                    s: [r, hh, r, base.s[3]],
                    ..base
                }),
                Shape::Capsule {
                    radius: r,
                    half_height: hh,
                } => {
                    self.insts[1].push(InstGpu {
                        s: [r, hh, r, base.s[3]],
                        ..base
                    });
                    for sign in [-1.0f32, 1.0] {
                        let off = rotate(q, [0.0, sign * hh, 0.0]);
                        let c = [t[0] + off[0], t[1] + off[1], t[2] + off[2], index as f32];
                        self.insts[2].push(InstGpu {
                            t: c,
                            s: [r, r, r, base.s[3]],
                            ..base
                        });
                    }
                }
            }
        }
        // front to back, so the depth test rejects hidden pixels before they are shaded
        let d2 = |i: &InstGpu| {
            let d = [i.t[0] - eye[0], i.t[1] - eye[1], i.t[2] - eye[2]];
            d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
        };
        for (v, &from) in self.insts.iter_mut().zip(&starts) {
            v[from..].sort_unstable_by(|a, b| d2(a).total_cmp(&d2(b)));
        }
        Ok(())
    }

    /// Draws the frames, `batch` per submission, and returns them as RGB8, frame after frame, row-major.
    pub fn render(&mut self, requests: &[FrameRequest]) -> Result<Vec<u8>, RenderError> {
        let mut out = Vec::new();
        self.render_into(requests, &mut out)?;
        Ok(out)
    }

    /// Like [`Renderer::render`], appending the frames to `out` (reuse it to keep the loop allocation-free).
    /// Batches are pipelined over the two slots: batch k+1 is set up and submitted before batch k is read back.
    pub fn render_into(
        &mut self,
        requests: &[FrameRequest],
        out: &mut Vec<u8>,
    ) -> Result<(), RenderError> {
        out.reserve(requests.len() * self.frame_bytes());
        let mut pending: Option<(usize, usize)> = None;
        for (i, chunk) in requests.chunks(self.cfg.batch).enumerate() {
            let slot = i % 2;
            let ranges = self.prepare(chunk, slot)?;
            let mut enc = self.device.create_command_encoder(&Default::default());
            self.encode_pass(&mut enc, slot, chunk.len(), &ranges);
            if let Some((ps, pn)) = pending {
                self.encode_copy(&mut enc, ps, pn);
            }
            self.queue.submit([enc.finish()]);
            if let Some((ps, pn)) = pending.take() {
                self.read_back(ps, pn, out)?;
            }
            pending = Some((slot, chunk.len()));
        }
        if let Some((ps, pn)) = pending {
            let mut enc = self.device.create_command_encoder(&Default::default());
            self.encode_copy(&mut enc, ps, pn);
            self.queue.submit([enc.finish()]);
            self.read_back(ps, pn, out)?;
        }
        Ok(())
    }

    /// Builds the batch's frames and instances and uploads them into the slot's buffers; returns, per mesh, the
    /// range of its instances in the upload, and per frame and mesh, that frame's range within it.
    fn prepare(
        &mut self,
        chunk: &[FrameRequest],
        slot: usize,
    ) -> Result<([(u32, u32); 3], Vec<[(u32, u32); 3]>), RenderError> {
        self.frames.clear();
        for v in &mut self.insts {
            v.clear();
        }
        for (i, f) in chunk.iter().enumerate() {
            self.push_frame(f, i as u32)?;
        }
        let total: usize = self.insts.iter().map(|v| v.len()).sum();
        if total > MAX_INSTANCES {
            return Err(RenderError::Config(format!(
                "{total} parts in one batch; at most {MAX_INSTANCES}"
            )));
        }
        // instances of each mesh are contiguous; frames are told apart by the index stored in each instance
        self.all.clear();
        let mut ranges = [(0u32, 0u32); 3];
        for (k, v) in self.insts.iter().enumerate() {
            ranges[k] = (self.all.len() as u32, (self.all.len() + v.len()) as u32);
            self.all.extend_from_slice(v);
        }
        let s = &self.slots[slot];
        self.queue
            .write_buffer(&s.frames_buf, 0, bytemuck::cast_slice(&self.frames));
        self.queue
            .write_buffer(&s.insts_buf, 0, bytemuck::cast_slice(&self.all));
        Ok((ranges, self.per_frame_ranges(chunk.len())))
    }

    fn encode_pass(
        &self,
        enc: &mut wgpu::CommandEncoder,
        slot: usize,
        frames: usize,
        (ranges, per_frame): &([(u32, u32); 3], Vec<[(u32, u32); 3]>),
    ) {
        let s = &self.slots[slot];
        let mut pass = enc.begin_render_pass(&wgpu::RenderPassDescriptor {
            label: Some("frames"),
            color_attachments: &[Some(wgpu::RenderPassColorAttachment {
                view: &s.color_view,
                resolve_target: None,
                depth_slice: None,
                ops: wgpu::Operations {
                    load: wgpu::LoadOp::Clear(wgpu::Color {
                        r: 0.55,
                        g: 0.6,
                        b: 0.65,
                        a: 1.0,
                    }),
                    store: wgpu::StoreOp::Store,
                },
            })],
            depth_stencil_attachment: Some(wgpu::RenderPassDepthStencilAttachment {
                view: &s.depth_view,
                depth_ops: Some(wgpu::Operations {
                    load: wgpu::LoadOp::Clear(1.0),
                    store: wgpu::StoreOp::Discard,
                }),
                stencil_ops: None,
            }),
            timestamp_writes: None,
            occlusion_query_set: None,
            multiview_mask: None,
        });
        pass.set_pipeline(&self.pipeline);
        pass.set_bind_group(0, &s.bind_group, &[]);
        pass.set_vertex_buffer(0, self.vertex_buf.slice(..));
        pass.set_index_buffer(self.index_buf.slice(..), wgpu::IndexFormat::Uint32);
        let (w, h) = (self.cfg.width, self.cfg.height);
        // one draw per frame and mesh over exactly that frame's instances; the viewport places the frame's tile
        for (fi, per_mesh) in per_frame.iter().enumerate().take(frames) {
            let (c, r) = (fi as u32 % self.cols, fi as u32 / self.cols);
            pass.set_viewport((c * w) as f32, (r * h) as f32, w as f32, h as f32, 0.0, 1.0);
            pass.set_scissor_rect(c * w, r * h, w, h);
            for (k, m) in self.meshes.iter().enumerate() {
                let (a, b) = per_mesh[k];
                if b > a {
                    let off = ranges[k].0;
                    pass.draw_indexed(
                        m.first_index..m.first_index + m.index_count,
                        m.base_vertex,
                        off + a..off + b,
                    );
                }
            }
        }
    }

    /// Copies the rows of tiles a batch of `frames` drew into the slot's readback buffer.
    fn encode_copy(&self, enc: &mut wgpu::CommandEncoder, slot: usize, frames: usize) {
        let s = &self.slots[slot];
        let used_rows = (frames as u32).div_ceil(self.cols);
        enc.copy_texture_to_buffer(
            wgpu::TexelCopyTextureInfo {
                texture: &s.color,
                mip_level: 0,
                origin: wgpu::Origin3d::ZERO,
                aspect: wgpu::TextureAspect::All,
            },
            wgpu::TexelCopyBufferInfo {
                buffer: &s.readback,
                layout: wgpu::TexelCopyBufferLayout {
                    offset: 0,
                    bytes_per_row: Some(self.padded_row),
                    rows_per_image: None,
                },
            },
            wgpu::Extent3d {
                width: self.cols * self.cfg.width,
                height: used_rows * self.cfg.height,
                depth_or_array_layers: 1,
            },
        );
    }

    /// Waits for a slot's copy, appends its `frames` as RGB8 to `out`, and frees the buffer for the next batch.
    fn read_back(&self, slot: usize, frames: usize, out: &mut Vec<u8>) -> Result<(), RenderError> {
        let s = &self.slots[slot];
        let used_rows = (frames as u32).div_ceil(self.cols);
        let slice = s
            .readback
            .slice(..(used_rows * self.cfg.height * self.padded_row) as u64);
        let (tx, rx) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| RenderError::Readback(e.to_string()))?;
        rx.recv()
            .map_err(|e| RenderError::Readback(e.to_string()))?
            .map_err(|e| RenderError::Readback(e.to_string()))?;
        {
            let data = slice
                .get_mapped_range()
                .map_err(|e| RenderError::Readback(e.to_string()))?;
            let (w, h) = (self.cfg.width as usize, self.cfg.height as usize);
            let start = out.len();
            out.resize(start + frames * w * h * 3, 0);
            for (fi, frame) in out[start..].chunks_exact_mut(w * h * 3).enumerate() {
                let (c, r) = (fi % self.cols as usize, fi / self.cols as usize);
                for (y, dst) in frame.chunks_exact_mut(w * 3).enumerate() {
                    let row = (r * h + y) * self.padded_row as usize + c * w * 4;
                    for (d, px) in dst
                        .chunks_exact_mut(3)
                        .zip(data[row..row + w * 4].chunks_exact(4))
                    {
                        d.copy_from_slice(&px[..3]);
                    }
                }
            }
        }
        s.readback.unmap();
        Ok(())
    }

    /// For each frame of the batch and each mesh: the range of that frame's instances within the mesh's group.
    fn per_frame_ranges(&self, frames: usize) -> Vec<[(u32, u32); 3]> {
        let mut out = vec![[(0u32, 0u32); 3]; frames];
        for (k, v) in self.insts.iter().enumerate() {
            let mut start = 0usize;
            for (fi, slot) in out.iter_mut().enumerate() {
                let mut end = start;
                while end < v.len() && v[end].t[3] as usize == fi {
                    end += 1;
                }
                slot[k] = (start as u32, end as u32);
                start = end;
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frustum_keeps_what_the_camera_sees_and_drops_what_is_behind_or_beside_it() {
        let vp = mat_mul(
            perspective(60f32.to_radians(), 1.0, 0.05, 20.0),
            look_at([0.0, 0.0, 1.0], [1.0, 0.0, 1.0]),
        );
        let f = Frustum::from_view_proj(&vp);
        assert!(f.may_see([2.0, 0.0, 1.0], 0.1), "straight ahead");
        assert!(!f.may_see([-2.0, 0.0, 1.0], 0.1), "behind");
        assert!(!f.may_see([1.0, 5.0, 1.0], 0.1), "far to the side");
        assert!(
            f.may_see([1.0, 0.9, 1.0], 0.5),
            "centre outside, sphere reaching in"
        );
        assert!(!f.may_see([30.0, 0.0, 1.0], 0.1), "beyond the far plane");
    }
}
