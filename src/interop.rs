//! The simulator -> burn hand-off on the device. burn allocates the observation
//! tensor; its wgpu buffer (a slice of one of burn's pooled pages, honouring offset and
//! size) receives the rendered pages by `copy_buffer_to_buffer` on the shared queue.
//! No host copy is involved.

use crate::error::{Error, Result};
use crate::sim::gpu::GpuSim;
use burn::tensor::{Device, Tensor};

/// The wgpu buffer, byte offset and byte size behind a float tensor on the wgpu device.
pub fn tensor_buffer<const D: usize>(t: &Tensor<D>) -> Result<(wgpu::Buffer, u64, u64)> {
    use burn::backend::Cube;
    use burn::cubecl::wgpu::WgpuServer;
    use burn_wgpu::{AutoCompiler, CubeBackend, CubeTensor};
    let fusion = t
        .clone()
        .try_into_primitive::<Cube>()
        .map_err(|e| Error::Gpu(format!("tensor is not on the wgpu device: {e:?}")))?;
    let fclient = fusion.client.clone();
    let cube: CubeTensor = fclient.resolve_tensor_float::<CubeBackend>(fusion);
    let managed = cube
        .client
        .get_resource::<WgpuServer<AutoCompiler>>(cube.handle.clone())
        .map_err(|e| Error::Gpu(format!("{e:?}")))?;
    let r = managed.resource();
    Ok((r.buffer.clone(), r.offset, r.size))
}

/// Copy the simulator's current observations into a new burn tensor [N, 4, H, W].
/// `dev` must be the burn device of the simulator's own `GpuContext`.
pub fn obs_tensor(sim: &GpuSim, dev: &Device) -> Result<Tensor<4>> {
    let res = sim.params.resolution as usize;
    let n = sim.num_envs() as usize;
    let obs = Tensor::<4>::zeros([n, 4, res, res], dev);
    let (buf, off, size) = tensor_buffer(&obs)?;
    let per = GpuSim::obs_bytes_per_env(sim.params.resolution);
    if size < per * n as u64 {
        return Err(Error::Gpu(format!(
            "burn's buffer holds {size} bytes, {} needed",
            per * n as u64
        )));
    }
    // burn's zero-fill must be queued before our copy overwrites the slice.
    dev.flush().map_err(|e| Error::Gpu(format!("{e:?}")))?;
    let mut enc = sim.ctx.device.create_command_encoder(&Default::default());
    for p in &sim.obs_pages {
        enc.copy_buffer_to_buffer(
            &p.buffer,
            0,
            &buf,
            off + p.first as u64 * per,
            Some(p.envs as u64 * per),
        );
    }
    sim.ctx.submit(enc);
    Ok(obs)
}

/// Copy an action tensor [N, 4] (f32, on the simulator's device) into the simulator's
/// action buffer, on the device.
pub fn actions_into_sim(sim: &GpuSim, actions: &Tensor<2>, dev: &Device) -> Result<()> {
    let n = sim.num_envs() as u64;
    let (buf, off, size) = tensor_buffer(actions)?;
    if size < n * 16 {
        return Err(Error::Gpu(format!(
            "action tensor holds {size} bytes, {} needed",
            n * 16
        )));
    }
    // the kernels that computed `actions` must be submitted before the copy
    dev.flush().map_err(|e| Error::Gpu(format!("{e:?}")))?;
    let mut enc = sim.ctx.device.create_command_encoder(&Default::default());
    enc.copy_buffer_to_buffer(&buf, off, sim.actions_buffer(), 0, Some(n * 16));
    sim.ctx.submit(enc);
    Ok(())
}
