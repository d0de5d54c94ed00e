//! The WGSL simulator. Owns the pipelines of `shaders/sim_step.wgsl` (entry points
//! `reset`, `step`), `shaders/render.wgsl` (`render`) and `shaders/policy.wgsl`
//! (`act_main`); each is compiled with `shaders/common.wgsl` prepended.
//!
//! One step is one command buffer: policy -> step -> render final observations of the
//! finished envs -> reset (auto and masked) -> render observations. Nothing is read
//! back unless asked. Observations live in pages (separate buffers) of at most
//! `envs_per_page` envs so that each page fits the device's binding and buffer limits
//! and its dispatch fits the workgroup-count limit.

use super::{EnvState, OBJ_SLOTS, Object, SimParams, SimSetup, StepInfo};
use crate::error::{Error, Result};
use crate::gpu::GpuContext;
use std::sync::Arc;

pub const COMMON_WGSL: &str = include_str!("../../shaders/common.wgsl");
pub const SIM_STEP_WGSL: &str = include_str!("../../shaders/sim_step.wgsl");
pub const RENDER_WGSL: &str = include_str!("../../shaders/render.wgsl");
pub const POLICY_WGSL: &str = include_str!("../../shaders/policy.wgsl");

const WG: u32 = 64;

/// One observation page: envs `first..first + envs`, laid out [envs, 4, H, W] f32.
pub struct Page {
    pub buffer: wgpu::Buffer,
    pub first: u32,
    pub envs: u32,
    bind_group: wgpu::BindGroup,
}

pub struct GpuSim {
    pub ctx: Arc<GpuContext>,
    pub params: SimParams,
    n: u32,
    states: wgpu::Buffer,
    objs: wgpu::Buffer,
    actions: wgpu::Buffer,
    info: wgpu::Buffer,
    reset_mask: wgpu::Buffer,
    step_bg: wgpu::BindGroup,
    policy_bg: wgpu::BindGroup,
    step_pl: wgpu::ComputePipeline,
    reset_pl: wgpu::ComputePipeline,
    render_pl: wgpu::ComputePipeline,
    policy_pl: wgpu::ComputePipeline,
    pub obs_pages: Vec<Page>,
    pub final_pages: Vec<Page>,
    render: bool,
    _uniforms: Vec<wgpu::Buffer>,
}

fn storage_entry(binding: u32, read_only: bool) -> wgpu::BindGroupLayoutEntry {
    wgpu::BindGroupLayoutEntry {
        binding,
        visibility: wgpu::ShaderStages::COMPUTE,
        ty: wgpu::BindingType::Buffer {
            ty: wgpu::BufferBindingType::Storage { read_only },
            has_dynamic_offset: false,
            min_binding_size: None,
        },
        count: None,
    }
}

fn uniform_entry() -> wgpu::BindGroupLayoutEntry {
    wgpu::BindGroupLayoutEntry {
        binding: 0,
        visibility: wgpu::ShaderStages::COMPUTE,
        ty: wgpu::BindingType::Buffer {
            ty: wgpu::BufferBindingType::Uniform,
            has_dynamic_offset: false,
            min_binding_size: None,
        },
        count: None,
    }
}

/// Build a compute pipeline from `common.wgsl` + `kernel`, with an explicit layout.
pub fn build_pipeline(
    device: &wgpu::Device,
    label: &str,
    kernel: &str,
    entry: &str,
    layout: &wgpu::BindGroupLayout,
) -> wgpu::ComputePipeline {
    let source = format!("{COMMON_WGSL}\n{kernel}");
    let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
        label: Some(label),
        source: wgpu::ShaderSource::Wgsl(source.into()),
    });
    let pl = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
        label: Some(label),
        bind_group_layouts: &[Some(layout)],
        immediate_size: 0,
    });
    device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
        label: Some(label),
        layout: Some(&pl),
        module: &module,
        entry_point: Some(entry),
        compilation_options: Default::default(),
        cache: None,
    })
}

fn bind(
    device: &wgpu::Device,
    layout: &wgpu::BindGroupLayout,
    buffers: &[&wgpu::Buffer],
) -> wgpu::BindGroup {
    let entries: Vec<wgpu::BindGroupEntry> = buffers
        .iter()
        .enumerate()
        .map(|(i, b)| wgpu::BindGroupEntry {
            binding: i as u32,
            resource: b.as_entire_binding(),
        })
        .collect();
    device.create_bind_group(&wgpu::BindGroupDescriptor {
        label: None,
        layout,
        entries: &entries,
    })
}

impl GpuSim {
    /// Bytes of one env's observation, [4, H, W] f32.
    pub fn obs_bytes_per_env(resolution: u32) -> u64 {
        16 * (resolution as u64) * (resolution as u64)
    }

    /// Most envs per observation page on this device (a multiple of 16).
    pub fn envs_per_page(limits: &wgpu::Limits, resolution: u32) -> u32 {
        let max_bind = limits
            .max_storage_buffer_binding_size
            .min(limits.max_buffer_size);
        let by_bytes = max_bind / Self::obs_bytes_per_env(resolution);
        let by_dispatch = limits.max_compute_workgroups_per_dimension as u64;
        let e = by_bytes.min(by_dispatch);
        if e >= 16 {
            (e / 16 * 16) as u32
        } else {
            e as u32
        }
    }

    /// Check an env count against the device limits; the error names the limit.
    pub fn check_limits(limits: &wgpu::Limits, n: u32, resolution: u32) -> Result<()> {
        let max_bind = limits.max_storage_buffer_binding_size;
        let need = [
            (
                "env states",
                n as u64 * std::mem::size_of::<EnvState>() as u64,
            ),
            (
                "objects",
                n as u64 * (OBJ_SLOTS * std::mem::size_of::<Object>()) as u64,
            ),
        ];
        for (what, bytes) in need {
            if bytes > max_bind {
                return Err(Error::DeviceLimit {
                    what: format!("{n} envs ({what})"),
                    limit: "max_storage_buffer_binding_size",
                    needed: bytes,
                    allowed: max_bind,
                });
            }
        }
        let groups = n.div_ceil(WG);
        if groups > limits.max_compute_workgroups_per_dimension {
            return Err(Error::DeviceLimit {
                what: format!("{n} envs (workgroups of {WG})"),
                limit: "max_compute_workgroups_per_dimension",
                needed: groups as u64,
                allowed: limits.max_compute_workgroups_per_dimension as u64,
            });
        }
        let pix_groups = (resolution * resolution).div_ceil(WG);
        if pix_groups > limits.max_compute_workgroups_per_dimension {
            return Err(Error::DeviceLimit {
                what: format!("a {resolution}x{resolution} image"),
                limit: "max_compute_workgroups_per_dimension",
                needed: pix_groups as u64,
                allowed: limits.max_compute_workgroups_per_dimension as u64,
            });
        }
        if Self::envs_per_page(limits, resolution) == 0 {
            return Err(Error::DeviceLimit {
                what: format!("one {resolution}x{resolution} observation"),
                limit: "max_storage_buffer_binding_size",
                needed: Self::obs_bytes_per_env(resolution),
                allowed: max_bind,
            });
        }
        Ok(())
    }

    pub fn new(ctx: Arc<GpuContext>, setup: &SimSetup, n: u32) -> Result<Self> {
        setup.validate(n)?;
        let res = setup.sim.resolution;
        Self::check_limits(&ctx.limits, n, res)?;
        let dev = &ctx.device;
        let oom = dev.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let invalid = dev.push_error_scope(wgpu::ErrorFilter::Validation);
        let params = setup.params(n);
        let storage = wgpu::BufferUsages::STORAGE
            | wgpu::BufferUsages::COPY_SRC
            | wgpu::BufferUsages::COPY_DST;
        let mk = |label: &str, size: u64| {
            dev.create_buffer(&wgpu::BufferDescriptor {
                label: Some(label),
                size: size.max(16),
                usage: storage,
                mapped_at_creation: false,
            })
        };
        let nn = n as u64;
        let states = mk("states", nn * 48);
        let objs = mk("objects", nn * OBJ_SLOTS as u64 * 48);
        let actions = mk("actions", nn * 16);
        let info = mk("info", nn * 32);
        let reset_mask = mk("reset_mask", nn * 4);
        let templates = mk("templates", (setup.catalog.templates.len() * 48) as u64);
        ctx.queue.write_buffer(
            &templates,
            0,
            bytemuck::cast_slice(&setup.catalog.templates),
        );
        let uniform = |p: &SimParams| {
            let b = dev.create_buffer(&wgpu::BufferDescriptor {
                label: Some("params"),
                size: std::mem::size_of::<SimParams>() as u64,
                usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            });
            ctx.queue.write_buffer(&b, 0, bytemuck::bytes_of(p));
            b
        };
        let main_u = uniform(&params);

        let step_layout = dev.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("sim_step"),
            entries: &[
                uniform_entry(),
                storage_entry(1, false),
                storage_entry(2, false),
                storage_entry(3, true),
                storage_entry(4, true),
                storage_entry(5, false),
                storage_entry(6, false),
            ],
        });
        let out_layout = dev.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("render/policy"),
            entries: &[
                uniform_entry(),
                storage_entry(1, false),
                storage_entry(2, false),
                storage_entry(3, false),
            ],
        });
        let step_pl = build_pipeline(dev, "sim_step", SIM_STEP_WGSL, "step", &step_layout);
        let reset_pl = build_pipeline(dev, "sim_reset", SIM_STEP_WGSL, "reset", &step_layout);
        let render_pl = build_pipeline(dev, "render", RENDER_WGSL, "render", &out_layout);
        let policy_pl = build_pipeline(dev, "policy", POLICY_WGSL, "act_main", &out_layout);
        let step_bg = bind(
            dev,
            &step_layout,
            &[
                &main_u,
                &states,
                &objs,
                &templates,
                &actions,
                &info,
                &reset_mask,
            ],
        );
        let policy_bg = bind(dev, &out_layout, &[&main_u, &states, &objs, &actions]);

        let per_page = Self::envs_per_page(&ctx.limits, res);
        let mut uniforms = vec![main_u, templates];
        let mut make_pages = |mode: u32, label: &str| {
            let mut pages = Vec::new();
            let mut first = 0u32;
            while first < n {
                let envs = per_page.min(n - first);
                let buffer = mk(label, envs as u64 * Self::obs_bytes_per_env(res));
                let mut p = params;
                p.env_offset = first;
                p.chunk_envs = envs;
                p.mode = mode;
                let u = uniform(&p);
                let bind_group = bind(dev, &out_layout, &[&u, &states, &objs, &buffer]);
                uniforms.push(u);
                pages.push(Page {
                    buffer,
                    first,
                    envs,
                    bind_group,
                });
                first += envs;
            }
            pages
        };
        let obs_pages = make_pages(0, "obs");
        let final_pages = make_pages(1, "final_obs");
        if let Some(e) = pollster::block_on(invalid.pop()) {
            return Err(Error::Gpu(format!(
                "simulator setup failed validation: {e}"
            )));
        }
        if let Some(e) = pollster::block_on(oom.pop()) {
            return Err(Error::Gpu(format!(
                "allocating {n} envs at {res}x{res} ({} MiB of observations): {e}",
                (2 * nn * Self::obs_bytes_per_env(res)) >> 20
            )));
        }
        let sim = GpuSim {
            ctx,
            params,
            n,
            states,
            objs,
            actions,
            info,
            reset_mask,
            step_bg,
            policy_bg,
            step_pl,
            reset_pl,
            render_pl,
            policy_pl,
            obs_pages,
            final_pages,
            render: setup.render,
            _uniforms: uniforms,
        };
        sim.ctx.queue.write_buffer(
            &sim.reset_mask,
            0,
            bytemuck::cast_slice(&vec![2u32; n as usize]),
        );
        let mut enc = sim.ctx.device.create_command_encoder(&Default::default());
        sim.encode_reset_render(&mut enc);
        sim.ctx.queue.submit([enc.finish()]);
        Ok(sim)
    }

    pub fn num_envs(&self) -> u32 {
        self.n
    }

    fn dispatch(
        &self,
        enc: &mut wgpu::CommandEncoder,
        pl: &wgpu::ComputePipeline,
        bg: &wgpu::BindGroup,
        x: u32,
        y: u32,
    ) {
        let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
            label: None,
            timestamp_writes: None,
        });
        pass.set_pipeline(pl);
        pass.set_bind_group(0, bg, &[]);
        pass.dispatch_workgroups(x, y, 1);
    }

    fn encode_render(&self, enc: &mut wgpu::CommandEncoder, pages: &[Page]) {
        if !self.render {
            return;
        }
        let hw = self.params.resolution * self.params.resolution;
        for p in pages {
            self.dispatch(enc, &self.render_pl, &p.bind_group, hw.div_ceil(WG), p.envs);
        }
    }

    fn encode_reset_render(&self, enc: &mut wgpu::CommandEncoder) {
        self.dispatch(enc, &self.reset_pl, &self.step_bg, self.n.div_ceil(WG), 1);
        self.encode_render(enc, &self.obs_pages);
    }

    /// Encode one step; with `policy` the behaviour policy writes the actions first.
    pub fn encode_step(&self, enc: &mut wgpu::CommandEncoder, policy: bool) {
        let groups = self.n.div_ceil(WG);
        if policy {
            self.dispatch(enc, &self.policy_pl, &self.policy_bg, groups, 1);
        }
        self.dispatch(enc, &self.step_pl, &self.step_bg, groups, 1);
        self.encode_render(enc, &self.final_pages);
        self.encode_reset_render(enc);
    }

    /// `k` steps of the configured behaviour policy in one submission.
    pub fn step_policy_n(&self, k: u32) {
        let mut enc = self.ctx.device.create_command_encoder(&Default::default());
        for _ in 0..k {
            self.encode_step(&mut enc, true);
        }
        self.ctx.queue.submit([enc.finish()]);
    }

    pub fn step_policy(&self) {
        self.step_policy_n(1);
    }

    /// One step with host-provided actions ([N] x 4).
    pub fn step(&self, actions: &[[f32; 4]]) {
        self.ctx
            .queue
            .write_buffer(&self.actions, 0, bytemuck::cast_slice(actions));
        let mut enc = self.ctx.device.create_command_encoder(&Default::default());
        self.encode_step(&mut enc, false);
        self.ctx.queue.submit([enc.finish()]);
    }

    /// Overwrite every env's state and objects ([N] and [N, OBJ_SLOTS]) and re-render.
    /// For tests and scripted scenes.
    pub fn write_scene(&self, states: &[EnvState], objects: &[Object]) {
        self.ctx
            .queue
            .write_buffer(&self.states, 0, bytemuck::cast_slice(states));
        self.ctx
            .queue
            .write_buffer(&self.objs, 0, bytemuck::cast_slice(objects));
        let mut enc = self.ctx.device.create_command_encoder(&Default::default());
        self.encode_render(&mut enc, &self.obs_pages);
        self.ctx.queue.submit([enc.finish()]);
    }

    /// Compile every kernel and report validation errors (used by tests and `info`).
    pub fn validate_shaders(ctx: Arc<GpuContext>) -> Result<()> {
        let scope = ctx.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let setup = SimSetup::new(Default::default(), super::PolicyKind::Random, 0);
        let sim = GpuSim::new(ctx.clone(), &setup, 1)?;
        sim.step_policy();
        ctx.wait()?;
        drop(sim);
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(Error::Gpu(format!("shader validation: {e}")));
        }
        Ok(())
    }

    /// The actions buffer [N, 4] f32 (a learned policy may write it on the device).
    pub fn actions_buffer(&self) -> &wgpu::Buffer {
        &self.actions
    }

    /// Start a new episode in every env whose mask entry is true.
    pub fn reset(&self, mask: &[bool]) {
        let m: Vec<u32> = (0..self.n as usize)
            .map(|i| mask.get(i).copied().unwrap_or(false) as u32)
            .collect();
        self.ctx
            .queue
            .write_buffer(&self.reset_mask, 0, bytemuck::cast_slice(&m));
        let mut enc = self.ctx.device.create_command_encoder(&Default::default());
        self.encode_reset_render(&mut enc);
        self.ctx.queue.submit([enc.finish()]);
    }

    fn read<T: bytemuck::Pod>(&self, buf: &wgpu::Buffer, count: usize) -> Result<Vec<T>> {
        let bytes = self
            .ctx
            .read_buffer(buf, 0, (count * std::mem::size_of::<T>()) as u64)?;
        Ok(bytemuck::pod_collect_to_vec(&bytes))
    }

    pub fn read_states(&self) -> Result<Vec<EnvState>> {
        self.read(&self.states, self.n as usize)
    }

    pub fn read_info(&self) -> Result<Vec<StepInfo>> {
        self.read(&self.info, self.n as usize)
    }

    pub fn read_actions(&self) -> Result<Vec<[f32; 4]>> {
        self.read(&self.actions, self.n as usize)
    }

    /// All objects, [N, OBJ_SLOTS].
    pub fn read_objects(&self) -> Result<Vec<Object>> {
        self.read(&self.objs, self.n as usize * OBJ_SLOTS)
    }

    fn read_pages(&self, pages: &[Page]) -> Result<Vec<f32>> {
        let per = Self::obs_bytes_per_env(self.params.resolution) as usize / 4;
        let mut out = Vec::with_capacity(self.n as usize * per);
        for p in pages {
            out.extend(self.read::<f32>(&p.buffer, p.envs as usize * per)?);
        }
        Ok(out)
    }

    /// Current observations [N, 4, H, W].
    pub fn read_obs(&self) -> Result<Vec<f32>> {
        self.read_pages(&self.obs_pages)
    }

    /// Final observations of the last finished episode of each env [N, 4, H, W].
    pub fn read_final_obs(&self) -> Result<Vec<f32>> {
        self.read_pages(&self.final_pages)
    }
}
