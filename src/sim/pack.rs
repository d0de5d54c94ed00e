//! Storage form of observations: RGB u8 [E, 3, H, W] and depth u16 [E, H, W].
//! Owns the pipelines of `shaders/pack.wgsl`; [`pack_cpu`] is its CPU reference.

use super::gpu::GpuSim;
use crate::error::Result;
use bytemuck::{Pod, Zeroable};

pub const PACK_WGSL: &str = include_str!("../../shaders/pack.wgsl");

/// Uniform of pack.wgsl. 16 bytes, no padding.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, Pod, Zeroable)]
pub struct PackParams {
    pub envs: u32,
    pub hw: u32,
    pub rgb_words: u32,
    pub depth_words: u32,
}

#[inline]
pub fn q8(v: f32) -> u8 {
    (v.clamp(0.0, 1.0) * 255.0 + 0.5).floor() as u8
}

#[inline]
pub fn q16(v: f32) -> u16 {
    (v.clamp(0.0, 1.0) * 65535.0 + 0.5).floor() as u16
}

/// CPU reference: pack `envs` observations [envs, 4, H, W] (hw = H * W).
pub fn pack_cpu(obs: &[f32], envs: usize, hw: usize) -> (Vec<u8>, Vec<u16>) {
    let mut rgb = Vec::with_capacity(envs * 3 * hw);
    let mut depth = Vec::with_capacity(envs * hw);
    for e in 0..envs {
        let b = e * 4 * hw;
        rgb.extend(obs[b..b + 3 * hw].iter().map(|&v| q8(v)));
        depth.extend(obs[b + 3 * hw..b + 4 * hw].iter().map(|&v| q16(v)));
    }
    (rgb, depth)
}

/// Packs a GPU simulator's observation pages on the device and reads the packed bytes.
pub struct Packer {
    pipe_rgb: wgpu::ComputePipeline,
    pipe_depth: wgpu::ComputePipeline,
    layout: wgpu::BindGroupLayout,
}

fn entry(binding: u32, ty: wgpu::BufferBindingType) -> wgpu::BindGroupLayoutEntry {
    wgpu::BindGroupLayoutEntry {
        binding,
        visibility: wgpu::ShaderStages::COMPUTE,
        ty: wgpu::BindingType::Buffer {
            ty,
            has_dynamic_offset: false,
            min_binding_size: None,
        },
        count: None,
    }
}

impl Packer {
    pub fn new(device: &wgpu::Device) -> Self {
        use wgpu::BufferBindingType::*;
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("pack"),
            entries: &[
                entry(0, Uniform),
                entry(1, Storage { read_only: true }),
                entry(2, Storage { read_only: false }),
                entry(3, Storage { read_only: false }),
            ],
        });
        let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("pack"),
            source: wgpu::ShaderSource::Wgsl(PACK_WGSL.into()),
        });
        let pl = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("pack"),
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        let mk = |e: &str| {
            device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some(e),
                layout: Some(&pl),
                module: &module,
                entry_point: Some(e),
                compilation_options: Default::default(),
                cache: None,
            })
        };
        Packer {
            pipe_rgb: mk("pack_rgb"),
            pipe_depth: mk("pack_depth"),
            layout,
        }
    }

    /// Pack the current observations of `sim` (all pages) and read them back:
    /// (RGB u8 [N, 3, H, W], depth u16 [N, H, W]).
    pub fn pack(&self, sim: &GpuSim, final_frames: bool) -> Result<(Vec<u8>, Vec<u16>)> {
        let ctx = &sim.ctx;
        let dev = &ctx.device;
        let hw = (sim.params.resolution * sim.params.resolution) as usize;
        let pages = if final_frames {
            &sim.final_pages
        } else {
            &sim.obs_pages
        };
        let mut rgb = Vec::with_capacity(sim.num_envs() as usize * 3 * hw);
        let mut depth = Vec::with_capacity(sim.num_envs() as usize * hw);
        for page in pages {
            let envs = page.envs as usize;
            let q = PackParams {
                envs: page.envs,
                hw: hw as u32,
                rgb_words: (envs * 3 * hw).div_ceil(4) as u32,
                depth_words: (envs * hw).div_ceil(2) as u32,
            };
            let ub = dev.create_buffer(&wgpu::BufferDescriptor {
                label: Some("pack params"),
                size: 16,
                usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            });
            ctx.queue.write_buffer(&ub, 0, bytemuck::bytes_of(&q));
            let out = |words: u32| {
                dev.create_buffer(&wgpu::BufferDescriptor {
                    label: Some("packed"),
                    size: (words as u64 * 4).max(16),
                    usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC,
                    mapped_at_creation: false,
                })
            };
            let rb = out(q.rgb_words);
            let db = out(q.depth_words);
            let bg = dev.create_bind_group(&wgpu::BindGroupDescriptor {
                label: None,
                layout: &self.layout,
                entries: &[
                    wgpu::BindGroupEntry {
                        binding: 0,
                        resource: ub.as_entire_binding(),
                    },
                    wgpu::BindGroupEntry {
                        binding: 1,
                        resource: page.buffer.as_entire_binding(),
                    },
                    wgpu::BindGroupEntry {
                        binding: 2,
                        resource: rb.as_entire_binding(),
                    },
                    wgpu::BindGroupEntry {
                        binding: 3,
                        resource: db.as_entire_binding(),
                    },
                ],
            });
            let mut enc = dev.create_command_encoder(&Default::default());
            {
                let mut pass = enc.begin_compute_pass(&Default::default());
                pass.set_bind_group(0, &bg, &[]);
                for (pipe, words) in [
                    (&self.pipe_rgb, q.rgb_words),
                    (&self.pipe_depth, q.depth_words),
                ] {
                    let groups = words.div_ceil(64);
                    pass.set_pipeline(pipe);
                    pass.dispatch_workgroups(groups.min(65535), groups.div_ceil(65535), 1);
                    ctx.traffic.add(&ctx.traffic.dispatches, 1);
                }
            }
            ctx.submit(enc);
            let r = ctx.read_buffer(&rb, 0, q.rgb_words as u64 * 4)?;
            rgb.extend_from_slice(&r[..envs * 3 * hw]);
            let d = ctx.read_buffer(&db, 0, q.depth_words as u64 * 4)?;
            depth.extend_from_slice(&bytemuck::pod_collect_to_vec::<u8, u16>(&d)[..envs * hw]);
        }
        Ok((rgb, depth))
    }
}
