//! The wgpu renderer: offscreen render-to-texture of many frames per submission (tiles of one atlas, one viewport
//! each), one copy and one readback per submission, RGB8 frames out. Works on real GPUs and on Mesa's software
//! drivers (lavapipe Vulkan, llvmpipe GL); with neither, it fails with a message naming what to install.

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
    bind_group: wgpu::BindGroup,
    frames_buf: wgpu::Buffer,
    insts_buf: wgpu::Buffer,
    vertex_buf: wgpu::Buffer,
    index_buf: wgpu::Buffer,
    meshes: [MeshRange; 3],
    color: wgpu::Texture,
    color_view: wgpu::TextureView,
    depth_view: wgpu::TextureView,
    readback: wgpu::Buffer,
    cols: u32,
    rows: u32,
    padded_row: u32,
    adapter: String,
    // per-submission scratch, reused
    frames: Vec<FrameGpu>,
    insts: [Vec<InstGpu>; 3],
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
        let storage = |binding| wgpu::BindGroupLayoutEntry {
            binding,
            visibility: wgpu::ShaderStages::VERTEX | wgpu::ShaderStages::FRAGMENT,
            ty: wgpu::BindingType::Buffer {
                ty: wgpu::BufferBindingType::Storage { read_only: true },
                has_dynamic_offset: false,
                min_binding_size: None,
            },
            count: None,
        };
        let bgl = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: None,
            entries: &[storage(0), storage(1)],
        });
        let bind_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: None,
            layout: &bgl,
            entries: &[
                wgpu::BindGroupEntry {
                    binding: 0,
                    resource: frames_buf.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 1,
                    resource: insts_buf.as_entire_binding(),
                },
            ],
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
        let color = device.create_texture(&wgpu::TextureDescriptor {
            label: Some("atlas"),
            size,
            mip_level_count: 1,
            sample_count: 1,
            dimension: wgpu::TextureDimension::D2,
            format: wgpu::TextureFormat::Rgba8Unorm,
            usage: wgpu::TextureUsages::RENDER_ATTACHMENT | wgpu::TextureUsages::COPY_SRC,
            view_formats: &[],
        });
        let depth = device.create_texture(&wgpu::TextureDescriptor {
            label: Some("depth"),
            size,
            mip_level_count: 1,
            sample_count: 1,
            dimension: wgpu::TextureDimension::D2,
            format: wgpu::TextureFormat::Depth32Float,
            usage: wgpu::TextureUsages::RENDER_ATTACHMENT,
            view_formats: &[],
        });
        let padded_row = (size.width * 4).div_ceil(256) * 256;
        let readback = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size: (padded_row * size.height) as u64,
            usage: wgpu::BufferUsages::COPY_DST | wgpu::BufferUsages::MAP_READ,
            mapped_at_creation: false,
        });
        Ok(Renderer {
            color_view: color.create_view(&Default::default()),
            depth_view: depth.create_view(&Default::default()),
            cfg: RenderConfig { batch, ..cfg },
            device,
            queue,
            pipeline,
            bind_group,
            frames_buf,
            insts_buf,
            vertex_buf,
            index_buf,
            meshes,
            color,
            readback,
            cols,
            rows,
            padded_row,
            adapter: adapter_name,
            frames: Vec::new(),
            insts: [Vec::new(), Vec::new(), Vec::new()],
        })
    }

    /// Name, backend and type of the adapter in use, e.g. `llvmpipe (LLVM 15.0.6, 256 bits) (Vulkan, Cpu)`.
    pub fn adapter(&self) -> &str {
        &self.adapter
    }

    pub fn config(&self) -> &RenderConfig {
        &self.cfg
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
        for part in &f.scene.parts {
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
        Ok(())
    }

    /// Draws the frames, `batch` per submission, and returns them as RGB8, frame after frame, row-major.
    pub fn render(&mut self, requests: &[FrameRequest]) -> Result<Vec<u8>, RenderError> {
        let mut out = Vec::with_capacity(requests.len() * self.frame_bytes());
        for chunk in requests.chunks(self.cfg.batch) {
            self.render_batch(chunk, &mut out)?;
        }
        Ok(out)
    }

    fn render_batch(
        &mut self,
        chunk: &[FrameRequest],
        out: &mut Vec<u8>,
    ) -> Result<(), RenderError> {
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
        let mut all = Vec::with_capacity(total);
        let mut ranges = [(0u32, 0u32); 3];
        for (k, v) in self.insts.iter().enumerate() {
            ranges[k] = (all.len() as u32, (all.len() + v.len()) as u32);
            all.extend_from_slice(v);
        }
        self.queue
            .write_buffer(&self.frames_buf, 0, bytemuck::cast_slice(&self.frames));
        self.queue
            .write_buffer(&self.insts_buf, 0, bytemuck::cast_slice(&all));
        let mut enc = self.device.create_command_encoder(&Default::default());
        {
            let mut pass = enc.begin_render_pass(&wgpu::RenderPassDescriptor {
                label: Some("frames"),
                color_attachments: &[Some(wgpu::RenderPassColorAttachment {
                    view: &self.color_view,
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
                    view: &self.depth_view,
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
            pass.set_bind_group(0, &self.bind_group, &[]);
            pass.set_vertex_buffer(0, self.vertex_buf.slice(..));
            pass.set_index_buffer(self.index_buf.slice(..), wgpu::IndexFormat::Uint32);
            let (w, h) = (self.cfg.width, self.cfg.height);
            // every frame draws all instances of each mesh, but only its own survive: the vertex shader places
            // another frame's instances with that frame's camera, and the viewport clips them to its tile
            // (instances are grouped per frame below so each draw covers exactly its frame's range)
            let per_frame = self.per_frame_ranges(chunk.len());
            for fi in 0..chunk.len() {
                let (c, r) = (fi as u32 % self.cols, fi as u32 / self.cols);
                pass.set_viewport((c * w) as f32, (r * h) as f32, w as f32, h as f32, 0.0, 1.0);
                pass.set_scissor_rect(c * w, r * h, w, h);
                for (k, m) in self.meshes.iter().enumerate() {
                    let (a, b) = per_frame[fi][k];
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
        enc.copy_texture_to_buffer(
            wgpu::TexelCopyTextureInfo {
                texture: &self.color,
                mip_level: 0,
                origin: wgpu::Origin3d::ZERO,
                aspect: wgpu::TextureAspect::All,
            },
            wgpu::TexelCopyBufferInfo {
                buffer: &self.readback,
                layout: wgpu::TexelCopyBufferLayout {
                    offset: 0,
                    bytes_per_row: Some(self.padded_row),
                    rows_per_image: None,
                },
            },
            wgpu::Extent3d {
                width: self.cols * self.cfg.width,
                height: self.rows * self.cfg.height,
                depth_or_array_layers: 1,
            },
        );
        self.queue.submit([enc.finish()]);
        let slice = self.readback.slice(..);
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
            for fi in 0..chunk.len() {
                let (c, r) = (fi % self.cols as usize, fi / self.cols as usize);
                for y in 0..h {
                    let row = (r * h + y) * self.padded_row as usize + c * w * 4;
                    for px in data[row..row + w * 4].chunks_exact(4) {
                        out.extend_from_slice(&px[..3]);
                    }
                }
            }
        }
        self.readback.unmap();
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
