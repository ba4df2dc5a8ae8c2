//! The tract implementation of [`Policy`]: every part's state spawned once at
//! start, inputs written into tensors allocated at start, only the commanded
//! branch run per frame.
//!
//! Owns the per-frame chain backbone → stage 1 → stage 2 of one branch, and
//! the CCM. Start-up ([`TractPolicy::new`]) allocates everything our code
//! uses; a step then allocates nothing in our code (the counting-allocator
//! test holds it to that). tract itself allocates inside each run (a fixed
//! number of blocks, the same every frame: the README reports the figure);
//! the vehicle binary runs on a fixed heap for that reason. Switching
//! command between frames only selects another branch's already spawned
//! states. A non-finite state value is refused before any part runs
//! ([`VehicleState::check_finite`]). The parts are timed with the monotonic clock for telemetry; the
//! times never feed a decision. Never panics: engine failures are errors.

use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

use tract_onnx::prelude::*;

use crate::model::bundle::{Bundle, BundleError, PlanTimes, PlannedPart, Plans};
use crate::model::contract::{
    CONTROL_LEN, Command, IMAGE_HEIGHT, IMAGE_WIDTH, Role, STOP_LEN, TOKENS, TokenGrid, part_io,
};
use crate::model::fast_ops::FastOps;
use crate::model::manifest::PreprocessingSpec;
use crate::model::policy::{Policy, PolicyError, PolicyInput, PolicyOutput, VehicleState};
use crate::model::preprocess::{Frame, Preprocessor};

/// Called with `true` before and `false` after each engine run; lets a test
/// attribute allocations to tract rather than to our code. A no-op by default.
pub type EngineHook = fn(bool);

fn no_hook(_: bool) {}

struct Part {
    path: String,
    state: TypedSimpleState,
    /// Outputs the contract gives this part's role.
    outputs: usize,
    /// Per-node times, when profiling ([`TractPolicy::enable_profiling`]).
    profile: Option<PartProfile>,
}

/// One node of a part's optimised plan, as the profile names it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NodeInfo {
    /// The node's id in the plan.
    pub id: usize,
    /// The node's name (from the ONNX graph, with tract's suffixes).
    pub name: String,
    /// The op (`OptMatMul`, `Softmax`, …).
    pub op: String,
    /// Its first output's shape and type.
    pub shape: String,
}

/// Whether a profiled op is matrix-multiply work, the packing that feeds
/// it, or everything else.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum OpKind {
    /// Matrix products: tract's `OptMatMul` (convolutions and linear layers
    /// end up there), any `MatMul`, `EinSum`, `Conv` or `Gemm` left, and
    /// statedrive's `StatedriveConv` and `StatedriveLinear`.
    MatMul,
    /// Packing and im2col, which lay out a product's inputs.
    Packing,
    /// The rest: element-wise, normalisation, softmax, shape ops.
    Other,
}

impl OpKind {
    /// The kind of an op, by its name.
    pub fn of(op: &str) -> OpKind {
        if op.contains("Pack") || op.contains("Im2col") {
            OpKind::Packing
        } else if ["MatMul", "EinSum", "Conv", "Gemm", "Linear"]
            .iter()
            .any(|k| op.contains(k))
        {
            OpKind::MatMul
        } else {
            OpKind::Other
        }
    }

    /// Its name in the profile.
    pub fn name(self) -> &'static str {
        match self {
            OpKind::MatMul => "matmul",
            OpKind::Packing => "packing",
            OpKind::Other => "other",
        }
    }
}

/// Every node's time in every profiled run of one part. Profiling
/// allocates (a sample per node per run): for `statedrive bench
/// --profile`, never on the vehicle's path.
#[derive(Debug, Clone)]
pub struct PartProfile {
    /// The part's file in the bundle.
    pub path: String,
    /// The nodes the plan runs, in its order.
    pub nodes: Vec<NodeInfo>,
    /// Times per node id (µs), one per run.
    samples: Vec<Vec<f64>>,
    /// This run's times per node id.
    current: Vec<std::time::Duration>,
    runs: usize,
}

impl PartProfile {
    fn new(path: &str, state: &TypedSimpleState) -> PartProfile {
        let plan = state.plan();
        let model = plan.model();
        let nodes: Vec<NodeInfo> = plan
            .order_without_consts()
            .iter()
            .map(|&id| {
                let node = model.node(id);
                let shape = node.outputs.first().map_or(String::new(), |o| {
                    format!("{:?} {:?}", o.fact.shape, o.fact.datum_type)
                });
                NodeInfo {
                    id,
                    name: node.name.clone(),
                    op: node.op().name().to_string(),
                    shape,
                }
            })
            .collect();
        let n = model.nodes().len();
        PartProfile {
            path: path.to_string(),
            nodes,
            samples: vec![Vec::new(); n],
            current: vec![std::time::Duration::ZERO; n],
            runs: 0,
        }
    }

    /// Runs profiled.
    pub fn runs(&self) -> usize {
        self.runs
    }

    /// The nodes' median times summed by [`OpKind`] (µs), in the kinds'
    /// order: where a part's time goes.
    pub fn by_kind(&self) -> std::collections::BTreeMap<OpKind, f64> {
        let mut by_kind = std::collections::BTreeMap::new();
        for (n, t) in self.medians() {
            *by_kind.entry(OpKind::of(&n.op)).or_insert(0.0) += t;
        }
        by_kind
    }

    /// Each node with its median time over the runs (µs), slowest first.
    pub fn medians(&self) -> Vec<(&NodeInfo, f64)> {
        let mut out: Vec<(&NodeInfo, f64)> = self
            .nodes
            .iter()
            .map(|n| {
                let mut v = self.samples.get(n.id).cloned().unwrap_or_default();
                v.sort_by(f64::total_cmp);
                (n, v.get(v.len() / 2).copied().unwrap_or(0.0))
            })
            .collect();
        out.sort_by(|a, b| b.1.total_cmp(&a.1));
        out
    }
}

impl Part {
    fn spawn(part: &PlannedPart, role: Role) -> Result<Part, PolicyError> {
        let state = part.plan.spawn().map_err(|e| PolicyError::Engine {
            part: part.path.clone(),
            message: format!("{e:#}"),
        })?;
        Ok(Part {
            path: part.path.clone(),
            state,
            outputs: part_io(role).1.len(),
            profile: None,
        })
    }

    /// Run the part; its outputs, checked to be as many as the contract says.
    fn run(&mut self, inputs: TVec<TValue>, hook: EngineHook) -> Result<TVec<TValue>, PolicyError> {
        hook(true);
        let result = match &mut self.profile {
            None => self.state.run(inputs),
            Some(p) => {
                let times = &mut p.current;
                let r = self
                    .state
                    .run_plan_with_eval(inputs, |ctx, st, node, input| {
                        let t = Instant::now();
                        let out = tract_onnx::tract_core::plan::eval(ctx, st, node, input);
                        if let Some(slot) = times.get_mut(node.id) {
                            *slot += t.elapsed();
                        }
                        out
                    });
                for (s, d) in p.samples.iter_mut().zip(p.current.iter_mut()) {
                    s.push(d.as_secs_f64() * 1e6);
                    *d = std::time::Duration::ZERO;
                }
                p.runs += 1;
                r
            }
        };
        hook(false);
        let out = result.map_err(|e| self.error(e))?;
        if out.len() != self.outputs {
            return Err(self.error(anyhow::anyhow!(
                "{} outputs, the contract says {}",
                out.len(),
                self.outputs
            )));
        }
        Ok(out)
    }

    fn error(&self, e: TractError) -> PolicyError {
        PolicyError::Engine {
            part: self.path.clone(),
            message: format!("{e:#}"),
        }
    }
}

struct Branch {
    stage1: Part,
    stage2: Part,
}

/// A buffer we own and hand to tract by reference count; tract drops its
/// reference at the end of each run, so we can write it again without
/// allocating.
struct Input {
    name: &'static str,
    tensor: Arc<Tensor>,
}

impl Input {
    fn zeros(name: &'static str, shape: &[usize]) -> Result<Input, PolicyError> {
        let tensor = Tensor::zero::<f32>(shape).map_err(|e| PolicyError::Engine {
            part: name.into(),
            message: format!("{e:#}"),
        })?;
        Ok(Input {
            name,
            tensor: Arc::new(tensor),
        })
    }

    /// Write the buffer in place through `f`, once tract has let go of it.
    fn write<R>(&mut self, f: impl FnOnce(&mut [f32]) -> R) -> Result<R, PolicyError> {
        let name = self.name;
        let busy = |why: &str| PolicyError::Engine {
            part: name.into(),
            message: format!("input buffer {why}"),
        };
        let tensor =
            Arc::get_mut(&mut self.tensor).ok_or_else(|| busy("still held by the engine"))?;
        let mut view = tensor
            .try_as_plain_ram_mut()
            .map_err(|_| busy("is not in plain memory"))?;
        let slice = view
            .as_slice_mut::<f32>()
            .map_err(|_| busy("is not float32"))?;
        Ok(f(slice))
    }

    fn read(&self) -> &[f32] {
        self.tensor
            .as_plain_ram()
            .and_then(|v| v.as_slice::<f32>().ok())
            .unwrap_or(&[])
    }

    fn value(&self) -> TValue {
        TValue::from_const(Arc::clone(&self.tensor))
    }
}

fn copy_out(part: &Part, value: &TValue, dst: &mut [f32]) -> Result<(), PolicyError> {
    let src = value
        .try_as_plain_ram()
        .and_then(|v| v.as_slice::<f32>())
        .map_err(|e| part.error(e))?;
    if src.len() != dst.len() {
        return Err(PolicyError::Engine {
            part: part.path.clone(),
            message: format!("output holds {} values, expected {}", src.len(), dst.len()),
        });
    }
    dst.copy_from_slice(src);
    Ok(())
}

/// The agent on tract: one spawned state per part, buffers from start.
pub struct TractPolicy {
    backbone: Part,
    ccm: Part,
    branches: [Option<Branch>; 4],
    preprocessor: Preprocessor,
    /// Where the backbone's tokens lie in the model's input.
    grid: TokenGrid,
    image: Input,
    state: Input,
    ccm_input: Input,
    /// The last backbone output and stage 1 sequence, kept between parts.
    features: Option<TValue>,
    seq: Option<TValue>,
    hook: EngineHook,
    startup: Startup,
}

/// What starting the policy took, part by part: `statedrive run` prints it
/// at start. Telemetry only; never feeds a decision.
#[derive(Debug, Clone, Default)]
pub struct Startup {
    /// [`Bundle::open`]: every file read, hashed and its graph checked.
    pub open: Duration,
    /// Each part: its planning steps and its first run.
    pub parts: Vec<PartStartup>,
    /// Every part's state spawned and the input buffers allocated.
    pub spawn: Duration,
}

/// One part's start-up.
#[derive(Debug, Clone)]
pub struct PartStartup {
    /// The part's file in the bundle.
    pub path: String,
    /// Load, declutter, optimise, plan.
    pub plan: PlanTimes,
    /// Its first run ([`TractPolicy::warm_up`]); zero until then.
    pub warm_up: Duration,
}

impl Startup {
    /// Every part's planning, summed.
    pub fn plan(&self) -> PlanTimes {
        self.parts
            .iter()
            .fold(PlanTimes::default(), |a, p| PlanTimes {
                load: a.load + p.plan.load,
                declutter: a.declutter + p.plan.declutter,
                optimise: a.optimise + p.plan.optimise,
                plan: a.plan + p.plan.plan,
            })
    }

    /// Every part's first run, summed.
    pub fn warm_up(&self) -> Duration {
        self.parts.iter().map(|p| p.warm_up).sum()
    }

    /// Open, plan, spawn and warm-up together.
    pub fn total(&self) -> Duration {
        self.open + self.plan().total() + self.spawn + self.warm_up()
    }
}

/// A bundle that did not load into a policy.
#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    /// The bundle failed a check or could not be planned.
    #[error(transparent)]
    Bundle(#[from] BundleError),
    /// A part's state could not be spawned, or the camera size is unusable.
    #[error(transparent)]
    Policy(#[from] PolicyError),
}

impl TractPolicy {
    /// Open the bundle at `dir` (every check of [`Bundle::open`]), plan it
    /// and spawn a policy for camera frames of `camera_width ×
    /// camera_height`: what every tool that runs one bundle does. The
    /// bundle comes back too, for its manifest.
    pub fn load(
        dir: impl AsRef<Path>,
        camera_width: usize,
        camera_height: usize,
    ) -> Result<(Bundle, TractPolicy), LoadError> {
        TractPolicy::load_with(dir, camera_width, camera_height, FastOps::ALL)
    }

    /// [`TractPolicy::load`] with a choice of statedrive's own ops
    /// (`statedrive bench --ops` measures them against tract's).
    pub fn load_with(
        dir: impl AsRef<Path>,
        camera_width: usize,
        camera_height: usize,
        ops: FastOps,
    ) -> Result<(Bundle, TractPolicy), LoadError> {
        TractPolicy::open_warm(dir, ops, |spec| spec.clone(), camera_width, camera_height)
    }

    /// [`TractPolicy::load`] for frames the bundle's preprocessing has
    /// already been applied to (the compact form of an episode: the
    /// model's 200 × 88, only the scale left to apply).
    pub fn load_applied(dir: impl AsRef<Path>) -> Result<(Bundle, TractPolicy), LoadError> {
        TractPolicy::open_warm(
            dir,
            FastOps::ALL,
            PreprocessingSpec::applied,
            IMAGE_WIDTH,
            IMAGE_HEIGHT,
        )
    }

    /// Open (timed), plan with `ops`, spawn with the preprocessing
    /// `preprocessing` derives from the manifest's, and warm every part up.
    fn open_warm(
        dir: impl AsRef<Path>,
        ops: FastOps,
        preprocessing: impl FnOnce(&PreprocessingSpec) -> PreprocessingSpec,
        camera_width: usize,
        camera_height: usize,
    ) -> Result<(Bundle, TractPolicy), LoadError> {
        let t = Instant::now();
        let bundle = Bundle::open(dir)?;
        let open = t.elapsed();
        let plans = bundle.plan_with(ops)?;
        let spec = preprocessing(&bundle.manifest().preprocessing);
        let mut policy = TractPolicy::new(&plans, &spec, camera_width, camera_height)?;
        policy.grid = bundle.manifest().model.token_grid();
        policy.startup.open = open;
        policy.warm_up()?;
        Ok((bundle, policy))
    }

    /// Spawn every part's state and allocate every buffer, for frames of
    /// `camera_width × camera_height`.
    pub fn new(
        plans: &Plans,
        preprocessing: &PreprocessingSpec,
        camera_width: usize,
        camera_height: usize,
    ) -> Result<TractPolicy, PolicyError> {
        let t = Instant::now();
        let mut branches: [Option<Branch>; 4] = [None, None, None, None];
        for (command, s1, s2) in &plans.branches {
            branches[command.index()] = Some(Branch {
                stage1: Part::spawn(s1, Role::Stage1)?,
                stage2: Part::spawn(s2, Role::Stage2)?,
            });
        }
        let mut policy = TractPolicy {
            backbone: Part::spawn(&plans.backbone, Role::Backbone)?,
            ccm: Part::spawn(&plans.ccm, Role::Ccm)?,
            branches,
            preprocessor: Preprocessor::new(preprocessing, camera_width, camera_height)?,
            image: Input::zeros("image", &[1, 3, IMAGE_HEIGHT, IMAGE_WIDTH])?,
            state: Input::zeros("state", &[1, 4])?,
            ccm_input: Input::zeros("ccm_input", &[1, 4])?,
            features: None,
            seq: None,
            hook: no_hook,
            startup: Startup::default(),
            grid: TokenGrid::PAPER,
        };
        policy.startup.spawn = t.elapsed();
        policy.startup.parts = plans
            .all()
            .into_iter()
            .map(|p| PartStartup {
                path: p.path.clone(),
                plan: p.times,
                warm_up: Duration::ZERO,
            })
            .collect();
        Ok(policy)
    }

    /// Run every part once, each branch included, on the zero image and
    /// state, so that no tick pays a part's first run (tract sizes its
    /// scratch space then); the outputs are dropped. [`TractPolicy::load`]
    /// does it; the times land in [`TractPolicy::startup`].
    pub fn warm_up(&mut self) -> Result<(), PolicyError> {
        let mut times: Vec<(String, Duration)> = Vec::new();
        let mut out = PolicyOutput::default();
        let t = Instant::now();
        self.run_backbone()?;
        times.push((self.backbone.path.clone(), t.elapsed()));
        for command in Command::ALL {
            let Some(b) = &self.branches[command.index()] else {
                continue;
            };
            let (p1, p2) = (b.stage1.path.clone(), b.stage2.path.clone());
            let t = Instant::now();
            self.run_stage1(command, VehicleState::default(), &mut out)?;
            times.push((p1, t.elapsed()));
            let t = Instant::now();
            self.run_stage2(command, &mut out)?;
            times.push((p2, t.elapsed()));
        }
        let t = Instant::now();
        self.next_speed(0.0, 0.0, 0.0, 0.0)?;
        times.push((self.ccm.path.clone(), t.elapsed()));
        self.features = None;
        self.seq = None;
        for (path, d) in times {
            if let Some(p) = self.startup.parts.iter_mut().find(|p| p.path == path) {
                p.warm_up = d;
            }
        }
        Ok(())
    }

    /// The camera's crop box the model sees, `[left, top, right, bottom)`
    /// in frame pixels.
    pub fn crop_box(&self) -> [usize; 4] {
        self.preprocessor.crop_box()
    }

    /// Where the tokens lie in the model's input (the manifest's backbone;
    /// the paper's for a policy built by [`TractPolicy::new`]).
    pub fn token_grid(&self) -> TokenGrid {
        self.grid
    }

    /// What starting this policy took, part by part.
    pub fn startup(&self) -> &Startup {
        &self.startup
    }

    /// Install an [`EngineHook`] (tests use it to attribute allocations).
    pub fn with_engine_hook(mut self, hook: EngineHook) -> TractPolicy {
        self.hook = hook;
        self
    }

    /// Time every node of every part from now on (allocates per run: for
    /// the bench's profile, never the vehicle's loop).
    pub fn enable_profiling(&mut self) {
        let mut parts: Vec<&mut Part> = vec![&mut self.backbone, &mut self.ccm];
        for b in self.branches.iter_mut().flatten() {
            parts.push(&mut b.stage1);
            parts.push(&mut b.stage2);
        }
        for p in parts {
            p.profile = Some(PartProfile::new(&p.path, &p.state));
        }
    }

    /// The profiles of the parts that ran since [`TractPolicy::enable_profiling`]:
    /// the backbone, then each branch's stages, then the CCM.
    pub fn profiles(&self) -> Vec<&PartProfile> {
        let mut parts: Vec<&Part> = vec![&self.backbone];
        for b in self.branches.iter().flatten() {
            parts.push(&b.stage1);
            parts.push(&b.stage2);
        }
        parts.push(&self.ccm);
        parts
            .into_iter()
            .filter_map(|p| p.profile.as_ref())
            .filter(|p| p.runs > 0)
            .collect()
    }

    /// The camera size this policy was built for.
    pub fn camera_size(&self) -> (usize, usize) {
        self.preprocessor.frame_size()
    }

    /// Preprocess `frame` into the image input tensor (no allocation).
    pub fn preprocess(&mut self, frame: Frame<'_>) -> Result<(), PolicyError> {
        let pre = &mut self.preprocessor;
        self.image.write(|out| pre.run(frame, out))??;
        Ok(())
    }

    /// The preprocessed image input (after [`TractPolicy::preprocess`]).
    pub fn input_image(&self) -> &[f32] {
        self.image.read()
    }

    fn branch(&mut self, command: Command) -> Result<&mut Branch, PolicyError> {
        self.branches[command.index()]
            .as_mut()
            .ok_or(PolicyError::MissingBranch(command))
    }

    /// Run the backbone on the image in the input tensor; keeps the features.
    pub fn run_backbone(&mut self) -> Result<(), PolicyError> {
        self.features = None;
        let mut out = self.backbone.run(tvec!(self.image.value()), self.hook)?;
        self.features = Some(out.swap_remove(0));
        Ok(())
    }

    /// Run stage 1 of `command` on the kept features and `state`; writes the
    /// stop signals and attention map into `out` and keeps the sequence.
    pub fn run_stage1(
        &mut self,
        command: Command,
        state: VehicleState,
        out: &mut PolicyOutput,
    ) -> Result<(), PolicyError> {
        let values = state.check_finite()?.to_array();
        self.state.write(|buf| buf.copy_from_slice(&values))?;
        self.seq = None;
        let hook = self.hook;
        let state_value = self.state.value();
        let features = self.features.clone();
        let branch = self.branch(command)?;
        let features = features.ok_or_else(|| {
            branch
                .stage1
                .error(anyhow::anyhow!("no features: run the backbone first"))
        })?;
        let mut s1 = branch.stage1.run(tvec!(features, state_value), hook)?;
        copy_out(&branch.stage1, &s1[1], &mut out.stop)?;
        copy_out(&branch.stage1, &s1[2], &mut out.attention1)?;
        self.seq = Some(s1.swap_remove(0));
        Ok(())
    }

    /// Run stage 2 of `command` on the kept sequence; writes the controls and
    /// attention map into `out`.
    pub fn run_stage2(
        &mut self,
        command: Command,
        out: &mut PolicyOutput,
    ) -> Result<(), PolicyError> {
        let hook = self.hook;
        let seq = self.seq.clone();
        let branch = self.branch(command)?;
        let seq = seq.ok_or_else(|| {
            branch
                .stage2
                .error(anyhow::anyhow!("no sequence: run stage 1 first"))
        })?;
        let s2 = branch.stage2.run(tvec!(seq), hook)?;
        let mut controls = [0.0f32; CONTROL_LEN];
        copy_out(&branch.stage2, &s2[0], &mut controls)?;
        copy_out(&branch.stage2, &s2[1], &mut out.attention2)?;
        [out.steer, out.throttle, out.brake] = controls;
        Ok(())
    }
}

impl Policy for TractPolicy {
    fn step(&mut self, input: &PolicyInput<'_>, out: &mut PolicyOutput) -> Result<(), PolicyError> {
        if !self.has_branch(input.command) {
            return Err(PolicyError::MissingBranch(input.command));
        }
        input.state.check_finite()?;
        let t0 = Instant::now();
        self.preprocess(input.frame)?;
        let t1 = Instant::now();
        self.run_backbone()?;
        let t2 = Instant::now();
        self.run_stage1(input.command, input.state, out)?;
        let t3 = Instant::now();
        self.run_stage2(input.command, out)?;
        let t4 = Instant::now();
        out.timings.preprocess = t1 - t0;
        out.timings.backbone = t2 - t1;
        out.timings.stage1 = t3 - t2;
        out.timings.stage2 = t4 - t3;
        Ok(())
    }

    fn next_speed(
        &mut self,
        steer: f32,
        throttle: f32,
        brake: f32,
        speed: f32,
    ) -> Result<f32, PolicyError> {
        let state = VehicleState {
            speed,
            steer,
            throttle,
            brake,
        };
        let values = [steer, throttle, brake, state.check_finite()?.speed];
        self.ccm_input.write(|buf| buf.copy_from_slice(&values))?;
        let out = self.ccm.run(tvec!(self.ccm_input.value()), self.hook)?;
        let mut v = [0.0f32; 1];
        copy_out(&self.ccm, &out[0], &mut v)?;
        Ok(v[0])
    }

    fn has_branch(&self, command: Command) -> bool {
        self.branches[command.index()].is_some()
    }
}

// Keep the sizes the output arrays rely on tied to the contract.
const _: () = assert!(STOP_LEN == 3 && TOKENS == 72);
