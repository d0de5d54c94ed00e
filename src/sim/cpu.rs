//! The CPU reference simulator: the functions of [`super::model`] over a batch,
//! spread over the machine's cores with scoped threads.

use super::model::{policy_action, render_env, reset_env, step_env};
use super::{EnvState, FLAG_IDLE, OBJ_SLOTS, Object, SimParams, SimSetup, StepInfo, Template};

pub struct CpuSim {
    pub params: SimParams,
    pub templates: Vec<Template>,
    pub states: Vec<EnvState>,
    /// [N, OBJ_SLOTS] objects (only the first n_objects of each env are used).
    pub objs: Vec<Object>,
    /// [N, 4, H, W] current observation.
    pub obs: Vec<f32>,
    /// [N, 4, H, W] final observation of the last finished episode of each env.
    pub final_obs: Vec<f32>,
    pub info: Vec<StepInfo>,
    threads: usize,
    render: bool,
}

fn par_chunks<T: Send, F>(data: &mut [T], per: usize, threads: usize, f: F)
where
    F: Fn(usize, &mut [T]) + Sync,
{
    if threads <= 1 || data.len() <= per {
        for (i, c) in data.chunks_mut(per).enumerate() {
            f(i, c);
        }
        return;
    }
    let n_items = data.len() / per;
    let per_thread = n_items.div_ceil(threads) * per;
    std::thread::scope(|s| {
        for (t, chunk) in data.chunks_mut(per_thread).enumerate() {
            let f = &f;
            s.spawn(move || {
                for (i, c) in chunk.chunks_mut(per).enumerate() {
                    f(t * (per_thread / per) + i, c);
                }
            });
        }
    });
}

impl CpuSim {
    pub fn new(setup: &SimSetup, num_envs: u32) -> Self {
        let params = setup.params(num_envs);
        let n = num_envs as usize;
        let hw = (params.resolution * params.resolution) as usize;
        let mut sim = CpuSim {
            params,
            templates: setup.catalog.templates.clone(),
            states: vec![EnvState::default(); n],
            objs: vec![Object::default(); n * OBJ_SLOTS],
            obs: vec![0.0; n * 4 * hw],
            final_obs: vec![0.0; n * 4 * hw],
            info: vec![StepInfo::default(); n],
            threads: std::thread::available_parallelism()
                .map(|v| v.get())
                .unwrap_or(1),
            render: setup.render,
        };
        let p = sim.params;
        let no = p.n_objects as usize;
        for i in 0..n {
            let objs = &mut sim.objs[i * OBJ_SLOTS..i * OBJ_SLOTS + no];
            reset_env(&p, &sim.templates, i as u32, 0, &mut sim.states[i], objs);
        }
        sim.render_all();
        sim
    }

    pub fn num_envs(&self) -> usize {
        self.states.len()
    }

    fn hw(&self) -> usize {
        (self.params.resolution * self.params.resolution) as usize
    }

    /// Render every env into `obs`.
    pub fn render_all(&mut self) {
        if !self.render {
            return;
        }
        let per = 4 * self.hw();
        let p = self.params;
        let states = &self.states;
        let objs = &self.objs;
        let no = p.n_objects as usize;
        par_chunks(&mut self.obs, per, self.threads, |i, out| {
            if states[i].flags & FLAG_IDLE != 0 {
                return; // unchanged since its terminal frame
            }
            render_env(
                &p,
                &states[i],
                &objs[i * OBJ_SLOTS..i * OBJ_SLOTS + no],
                out,
            );
        });
    }

    /// Start a new episode (episode + 1) in every env whose mask entry is true.
    pub fn reset(&mut self, mask: &[bool]) {
        let p = self.params;
        let no = p.n_objects as usize;
        for (i, &m) in mask.iter().enumerate().take(self.states.len()) {
            if m {
                let ep = self.states[i].episode + 1;
                let objs = &mut self.objs[i * OBJ_SLOTS..i * OBJ_SLOTS + no];
                reset_env(&p, &self.templates, i as u32, ep, &mut self.states[i], objs);
            }
        }
        self.render_all();
    }

    /// Actions of the configured behaviour policy for the current states, [N, 4].
    pub fn policy_actions(&self) -> Vec<[f32; 4]> {
        let p = self.params;
        let no = p.n_objects as usize;
        (0..self.states.len())
            .map(|i| {
                policy_action(
                    &p,
                    i as u32,
                    &self.states[i],
                    &self.objs[i * OBJ_SLOTS..i * OBJ_SLOTS + no],
                )
            })
            .collect()
    }

    /// One step of every env with the given actions ([N] x 4).
    pub fn step(&mut self, actions: &[[f32; 4]]) {
        let p = self.params;
        let no = p.n_objects as usize;
        let per = 4 * self.hw();
        for (i, (st, a)) in self.states.iter_mut().zip(actions).enumerate() {
            let objs = &self.objs[i * OBJ_SLOTS..i * OBJ_SLOTS + no];
            self.info[i] = step_env(&p, i as u32, st, objs, *a);
        }
        // final observations of the finished envs
        if self.render {
            let states = &self.states;
            let info = &self.info;
            let objs = &self.objs;
            par_chunks(&mut self.final_obs, per, self.threads, |i, out| {
                if info[i].done != 0 {
                    render_env(
                        &p,
                        &states[i],
                        &objs[i * OBJ_SLOTS..i * OBJ_SLOTS + no],
                        out,
                    );
                }
            });
        }
        if p.auto_reset != 0 {
            for i in 0..self.states.len() {
                if self.info[i].done != 0 {
                    let ep = self.states[i].episode + 1;
                    let objs = &mut self.objs[i * OBJ_SLOTS..i * OBJ_SLOTS + no];
                    reset_env(&p, &self.templates, i as u32, ep, &mut self.states[i], objs);
                }
            }
        }
        self.render_all();
    }

    /// Step with the configured behaviour policy.
    pub fn step_policy(&mut self) {
        let a = self.policy_actions();
        self.step(&a);
    }
}
