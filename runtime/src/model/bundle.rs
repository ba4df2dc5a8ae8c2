//! Open a model bundle: manifest, hashes, ONNX graph I/O, then tract plans.
//!
//! Owns the start-up checks that decide whether a bundle may drive: the
//! manifest is parsed and validated ([`crate::model::manifest`]); every
//! part must be a regular file inside the bundle folder (symbolic links are
//! resolved first) whose size is the manifest's before it is read
//! ([`crate::files`]: no FIFO or device can block or flood the check); it
//! is read once, its sha256 compared with the manifest, its ONNX graph
//! parsed and its declared input/output names and shapes compared with the
//! contract; then each part is typed with its fixed shapes, the output
//! shapes tract computes from them are checked against the contract (a
//! graph may declare one shape and compute another), and it is optimised
//! and planned once ([`Bundle::plan`]). All of this happens at start and may
//! allocate; nothing here runs on the tick. Every error names the file and
//! the field; nothing panics.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use sha2::{Digest, Sha256};
use tract_onnx::pb;
use tract_onnx::prelude::*;

use crate::files::{self, FileError, MIB};
use crate::model::contract::{Command, Role, TensorSpec, part_io};
use crate::model::fast_ops::FastOps;
use crate::model::manifest::{Manifest, ManifestError, PartRef};

/// The largest `manifest.json` read (a real one is about 20 KiB).
pub const MANIFEST_LIMIT: u64 = MIB;

/// The largest part read (the paper's backbone is about 1 MiB).
pub const PART_LIMIT: u64 = 512 * MIB;

/// A tract plan ready to spawn states from.
pub type Plan = Arc<TypedSimplePlan>;

/// A bundle that cannot be used, naming the file and what was wrong.
#[derive(Debug, thiserror::Error)]
pub enum BundleError {
    /// A file could not be read.
    #[error("{path}: cannot read: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// A file is not a regular file inside the bundle, or is too large.
    #[error(transparent)]
    File(#[from] FileError),
    /// A part resolves (through a symbolic link) outside the bundle folder.
    #[error("{path}: resolves to {target}, outside the bundle folder")]
    Outside {
        /// The part as named by the manifest.
        path: PathBuf,
        /// Where it resolves.
        target: PathBuf,
    },
    /// The manifest is malformed or breaks the contract.
    #[error("{path}: {source}")]
    Manifest {
        /// The manifest file.
        path: PathBuf,
        /// What is wrong.
        source: ManifestError,
    },
    /// A file's size differs from the manifest's `bytes`.
    #[error("{path}: {actual} bytes, the manifest's field `bytes` says {expected}")]
    Size {
        /// The file.
        path: PathBuf,
        /// From the manifest.
        expected: u64,
        /// On disk.
        actual: u64,
    },
    /// A file's sha256 differs from the manifest's.
    #[error("{path}: sha256 {actual} does not match the manifest's field `sha256` {expected}")]
    Hash {
        /// The file.
        path: PathBuf,
        /// From the manifest.
        expected: String,
        /// Of the file.
        actual: String,
    },
    /// Not a readable ONNX model.
    #[error("{path}: not a readable ONNX model: {message}")]
    Onnx {
        /// The file.
        path: PathBuf,
        /// The parser's message.
        message: String,
    },
    /// The graph's inputs or outputs differ from the contract.
    #[error("{path}: graph {kind} are {found}, the manifest and contract say {expected}")]
    GraphIo {
        /// The file.
        path: PathBuf,
        /// `inputs` or `outputs`.
        kind: &'static str,
        /// What the graph declares.
        found: String,
        /// What the contract says.
        expected: String,
    },
    /// A stage's graph is not the model the manifest's `model.stages` says:
    /// a two-stage model's stage 1 attends (`model.depth` softmaxes), a
    /// single stage's stage 1 is the token embedding alone (none); stage 2
    /// attends in both.
    #[error(
        "{path}: the graph has {found} attention layers (Softmax nodes), where the manifest's \
         model.stages {stages} and model.depth {depth} say {expected}: the manifest does not describe this file"
    )]
    Stages {
        /// The file.
        path: PathBuf,
        /// The manifest's `model.stages`.
        stages: usize,
        /// The manifest's `model.depth`.
        depth: usize,
        /// Softmax nodes the graph holds.
        found: usize,
        /// Softmax nodes the manifest implies.
        expected: usize,
    },
    /// tract could not type, optimise or plan a part.
    #[error("{path}: {stage} failed: {message}")]
    Engine {
        /// The file.
        path: PathBuf,
        /// `loading`, `typing`, `optimising` or `planning`.
        stage: &'static str,
        /// tract's message.
        message: String,
    },
}

/// What `check-bundle` reports about one file.
#[derive(Debug, Clone)]
pub struct PartInfo {
    /// Relative path.
    pub path: String,
    /// Role.
    pub role: Role,
    /// Branch, for stages.
    pub command: Option<Command>,
    /// sha256 (checked).
    pub sha256: String,
    /// File size.
    pub bytes: u64,
    /// Parameters as counted by torch at export (from the manifest).
    pub parameters: u64,
    /// Float weights stored in the ONNX initializers (identical tensors are
    /// stored once, so this can be below `parameters`).
    pub stored_weights: u64,
    /// Fixed inputs.
    pub inputs: &'static [TensorSpec],
    /// Fixed outputs.
    pub outputs: &'static [TensorSpec],
}

/// A bundle whose manifest, hashes and graph I/O have been checked.
#[derive(Debug)]
pub struct Bundle {
    root: PathBuf,
    manifest: Manifest,
    parts: Vec<(PartInfo, pb::ModelProto)>,
}

/// A planned part: its file and its tract plan.
#[derive(Debug, Clone)]
pub struct PlannedPart {
    /// Relative path (for error messages).
    pub path: String,
    /// The runnable plan.
    pub plan: Plan,
    /// How long each step of planning took (start-up telemetry).
    pub times: PlanTimes,
}

/// How long planning one part took, step by step: what `statedrive run`
/// reports at start. Telemetry only; never feeds a decision.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct PlanTimes {
    /// ONNX graph to a typed model (parsing the proto was part of
    /// [`Bundle::open`]), with the output-shape check.
    pub load: Duration,
    /// tract's declutter: the typed model simplified, target-independent
    /// (what tract's NNEF form could store instead of the ONNX file).
    pub declutter: Duration,
    /// tract's optimisation for this machine, and statedrive's op swaps.
    pub optimise: Duration,
    /// The optimised model into a runnable plan.
    pub plan: Duration,
}

impl PlanTimes {
    /// All four steps.
    pub fn total(&self) -> Duration {
        self.load + self.declutter + self.optimise + self.plan
    }
}

/// Every part planned: the backbone, the CCM and each branch's two stages.
#[derive(Debug, Clone)]
pub struct Plans {
    /// `backbone.onnx`.
    pub backbone: PlannedPart,
    /// `ccm.onnx`.
    pub ccm: PlannedPart,
    /// `(command, stage1, stage2)` per branch, in manifest order.
    pub branches: Vec<(Command, PlannedPart, PlannedPart)>,
}

impl Bundle {
    /// Read and check the bundle in `root` (manifest, sizes, hashes, graph I/O).
    pub fn open(root: impl AsRef<Path>) -> Result<Bundle, BundleError> {
        let root = root.as_ref().to_path_buf();
        let mpath = root.join("manifest.json");
        let text = files::read_to_string(&mpath, MANIFEST_LIMIT)?;
        let manifest = Manifest::parse(&text).map_err(|source| BundleError::Manifest {
            path: mpath.clone(),
            source,
        })?;
        let mut parts = Vec::new();
        for part in manifest.parts() {
            parts.push(check_file(&root, &manifest, &part)?);
        }
        Ok(Bundle {
            root,
            manifest,
            parts,
        })
    }

    /// The bundle's folder.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// The validated manifest.
    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    /// Every file, in load order.
    pub fn parts(&self) -> impl Iterator<Item = &PartInfo> {
        self.parts.iter().map(|(info, _)| info)
    }

    /// Type every part with its fixed shapes, optimise it and plan it, with
    /// statedrive's own ops ([`FastOps::ALL`]).
    pub fn plan(&self) -> Result<Plans, BundleError> {
        self.plan_with(FastOps::ALL)
    }

    /// [`Bundle::plan`] with a choice of statedrive's ops (`statedrive
    /// bench --ops` measures each against tract's own).
    pub fn plan_with(&self, ops: FastOps) -> Result<Plans, BundleError> {
        let mut backbone = None;
        let mut ccm = None;
        let mut stage1 = Vec::new();
        let mut branches = Vec::new();
        for (info, proto) in &self.parts {
            let (plan, times) = plan_part(
                &self.root.join(&info.path),
                info.inputs,
                info.outputs,
                proto,
                ops,
            )?;
            let planned = PlannedPart {
                path: info.path.clone(),
                plan,
                times,
            };
            match (info.role, info.command) {
                (Role::Backbone, _) => backbone = Some(planned),
                (Role::Ccm, _) => ccm = Some(planned),
                (Role::Stage1, Some(c)) => stage1.push((c, planned)),
                (Role::Stage2, Some(c)) => {
                    if let Some(pos) = stage1.iter().position(|(s, _)| *s == c) {
                        let (_, s1) = stage1.swap_remove(pos);
                        branches.push((c, s1, planned));
                    }
                }
                _ => {}
            }
        }
        // The manifest's validation guarantees both single parts exist.
        let missing = |what: &str| BundleError::Manifest {
            path: self.root.join("manifest.json"),
            source: ManifestError::Field {
                field: what.into(),
                problem: "missing".into(),
            },
        };
        Ok(Plans {
            backbone: backbone.ok_or_else(|| missing("backbone"))?,
            ccm: ccm.ok_or_else(|| missing("ccm.file"))?,
            branches,
        })
    }
}

fn check_file(
    root: &Path,
    manifest: &Manifest,
    part: &PartRef,
) -> Result<(PartInfo, pb::ModelProto), BundleError> {
    let path = root.join(&part.path);
    // validate() guarantees an entry for every part.
    let Some(spec) = manifest.files.get(&part.path) else {
        return Err(BundleError::Manifest {
            path: root.join("manifest.json"),
            source: ManifestError::Field {
                field: format!("files[{:?}]", part.path),
                problem: "missing".into(),
            },
        });
    };
    // Checked before a byte is read: a regular file inside the bundle
    // folder, of the declared size.
    let io = |source| BundleError::Io {
        path: path.clone(),
        source,
    };
    let target = path.canonicalize().map_err(io)?;
    let inside = root.canonicalize().map_err(io)?;
    if !target.starts_with(&inside) {
        return Err(BundleError::Outside { path, target });
    }
    let (_, actual) = files::open(&path, PART_LIMIT)?;
    if actual != spec.bytes {
        return Err(BundleError::Size {
            path,
            expected: spec.bytes,
            actual,
        });
    }
    let bytes = files::read(&path, spec.bytes)?;
    let digest = hex::encode(Sha256::digest(&bytes));
    if digest != spec.sha256 {
        return Err(BundleError::Hash {
            path,
            expected: spec.sha256.clone(),
            actual: digest,
        });
    }
    let proto = tract_onnx::onnx()
        .proto_model_for_read(&mut bytes.as_slice())
        .map_err(|e| BundleError::Onnx {
            path: path.clone(),
            message: format!("{e:#}"),
        })?;
    let (want_in, want_out) = part_io(part.role);
    let graph = proto.graph.as_ref().ok_or_else(|| BundleError::Onnx {
        path: path.clone(),
        message: "no graph".into(),
    })?;
    let inits: Vec<&str> = graph.initializer.iter().map(|t| t.name.as_str()).collect();
    let inputs: Vec<&pb::ValueInfoProto> = graph
        .input
        .iter()
        .filter(|v| !inits.contains(&v.name.as_str()))
        .collect();
    check_graph_io(&path, "inputs", &inputs, want_in)?;
    let outputs: Vec<&pb::ValueInfoProto> = graph.output.iter().collect();
    check_graph_io(&path, "outputs", &outputs, want_out)?;
    let model = &manifest.model;
    let attention = match part.role {
        Role::Stage1 if model.has_stop_stage() => Some(model.depth),
        Role::Stage1 => Some(0),
        Role::Stage2 => Some(model.depth),
        Role::Backbone | Role::Ccm => None,
    };
    if let Some(expected) = attention {
        let found = graph.node.iter().filter(|n| n.op_type == "Softmax").count();
        if found != expected {
            return Err(BundleError::Stages {
                path,
                stages: model.stages,
                depth: model.depth,
                found,
                expected,
            });
        }
    }
    let stored_weights = graph
        .initializer
        .iter()
        .filter(|t| t.data_type == pb::tensor_proto::DataType::Float as i32)
        .map(|t| t.dims.iter().map(|&d| d.max(0) as u64).product::<u64>())
        .sum();
    let info = PartInfo {
        path: part.path.clone(),
        role: part.role,
        command: part.command,
        sha256: digest,
        bytes: spec.bytes,
        parameters: spec.parameters,
        stored_weights,
        inputs: want_in,
        outputs: want_out,
    };
    Ok((info, proto))
}

/// `name [d0, d1, ...] dtype` of a graph value, or what makes it unusable.
fn describe(v: &pb::ValueInfoProto) -> (String, Option<Vec<usize>>, bool) {
    use pb::tensor_shape_proto::dimension::Value as Dim;
    use pb::type_proto::Value as Type;
    let Some(Type::TensorType(t)) = v.r#type.as_ref().and_then(|t| t.value.as_ref()) else {
        return (format!("{} (not a tensor)", v.name), None, false);
    };
    let float = t.elem_type == pb::tensor_proto::DataType::Float as i32;
    let dims: Option<Vec<usize>> = t.shape.as_ref().and_then(|s| {
        s.dim
            .iter()
            .map(|d| match d.value {
                Some(Dim::DimValue(n)) if n >= 0 => Some(n as usize),
                _ => None,
            })
            .collect()
    });
    let text = match &dims {
        Some(d) => format!(
            "{} {:?}{}",
            v.name,
            d,
            if float { "" } else { " (not float32)" }
        ),
        None => format!("{} (dynamic shape)", v.name),
    };
    (text, dims, float)
}

fn check_graph_io(
    path: &Path,
    kind: &'static str,
    got: &[&pb::ValueInfoProto],
    want: &[TensorSpec],
) -> Result<(), BundleError> {
    let described: Vec<(String, Option<Vec<usize>>, bool)> =
        got.iter().map(|v| describe(v)).collect();
    let ok = got.len() == want.len()
        && got
            .iter()
            .zip(&described)
            .zip(want)
            .all(|((v, d), w)| v.name == w.name && d.2 && d.1.as_deref() == Some(w.shape));
    if ok {
        return Ok(());
    }
    Err(BundleError::GraphIo {
        path: path.to_path_buf(),
        kind,
        found: format!("{:?}", described.iter().map(|d| &d.0).collect::<Vec<_>>()),
        expected: format!(
            "{:?}",
            want.iter()
                .map(|w| format!("{} {:?}", w.name, w.shape))
                .collect::<Vec<_>>()
        ),
    })
}

/// Type the part with its fixed input shapes, check that the shapes tract
/// computes for its outputs are the contract's (a graph can declare one
/// shape and compute another), then optimise and plan it.
fn plan_part(
    path: &Path,
    inputs: &[TensorSpec],
    outputs: &[TensorSpec],
    proto: &pb::ModelProto,
    ops: FastOps,
) -> Result<(Plan, PlanTimes), BundleError> {
    let t0 = Instant::now();
    let engine = |stage: &'static str| {
        move |e: TractError| BundleError::Engine {
            path: path.to_path_buf(),
            stage,
            message: format!("{e:#}"),
        }
    };
    let mut model = ops
        .framework()
        .model_for_proto_model(proto)
        .map_err(engine("loading"))?;
    for (i, spec) in inputs.iter().enumerate() {
        model
            .set_input_fact(i, f32::fact(spec.shape).into())
            .map_err(engine("typing"))?;
    }
    let typed = model.into_typed().map_err(engine("typing"))?;
    let computed: Vec<String> = (0..typed.outputs.len())
        .map(|i| match typed.output_fact(i) {
            Ok(f) => match f.shape.as_concrete() {
                Some(d) if f.datum_type == f32::datum_type() => format!("{d:?}"),
                Some(d) => format!("{d:?} ({:?})", f.datum_type),
                None => format!("{:?} (not fixed)", f.shape),
            },
            Err(e) => format!("unknown ({e})"),
        })
        .collect();
    let expected: Vec<String> = outputs.iter().map(|o| format!("{:?}", o.shape)).collect();
    if computed != expected {
        return Err(BundleError::GraphIo {
            path: path.to_path_buf(),
            kind: "outputs as computed",
            found: format!("{computed:?}"),
            expected: format!(
                "{:?}",
                outputs
                    .iter()
                    .map(|w| format!("{} {:?}", w.name, w.shape))
                    .collect::<Vec<_>>()
            ),
        });
    }
    let t1 = Instant::now();
    // `into_optimized`, in its two steps, timed apart.
    let mut optimized = typed.into_decluttered().map_err(engine("decluttering"))?;
    let t2 = Instant::now();
    // Our convolutions go in before tract lowers its own to matrix products.
    ops.rewrite_decluttered(&mut optimized)
        .map_err(engine("optimising"))?;
    ops.rewrite_linear(&mut optimized)
        .map_err(engine("optimising"))?;
    ops.rewrite_attention(&mut optimized)
        .map_err(engine("optimising"))?;
    optimized.optimize().map_err(engine("optimising"))?;
    ops.rewrite(&mut optimized).map_err(engine("optimising"))?;
    let t3 = Instant::now();
    let plan = optimized.into_runnable().map_err(engine("planning"))?;
    let t4 = Instant::now();
    let times = PlanTimes {
        load: t1 - t0,
        declutter: t2 - t1,
        optimise: t3 - t2,
        plan: t4 - t3,
    };
    Ok((plan, times))
}

/// The tract kernels a build selects on the machine it runs on: what the
/// docs/cross.md reports per target (`statedrive check-bundle DIR --kernels`).
#[derive(Debug, Clone, PartialEq)]
pub struct KernelReport {
    /// The instruction-set rung tract detected (`TRACT_CPU_ISA` edits it),
    /// e.g. `aarch64 neon (neon)` or `x86_64 fma (sse2,…,avx2,fma)`.
    pub isa: String,
    /// Per element-wise or reduction function, the f32 kernel tract picks.
    pub routines: Vec<(String, String)>,
    /// Per part, the matrix-multiply kernels of its `OptMatMul` nodes (and
    /// statedrive's: `statedrive_conv_<isa>`, `statedrive_linear_<isa>`,
    /// `statedrive_attention_<isa>`) with how many nodes use each, sorted
    /// by name.
    pub matmul: Vec<(String, Vec<(String, usize)>)>,
}

impl KernelReport {
    /// The parts grouped by their matrix-multiply kernels (the branches'
    /// stages share theirs): each group's parts, in report order, and its
    /// kernels as `NAME×COUNT` joined by spaces.
    pub fn matmul_groups(&self) -> Vec<(Vec<&str>, String)> {
        let mut groups: Vec<(Vec<&str>, String)> = Vec::new();
        for (part, mmm) in &self.matmul {
            let list: Vec<String> = mmm.iter().map(|(n, c)| format!("{n}×{c}")).collect();
            let list = list.join(" ");
            match groups.iter_mut().find(|g| g.1 == list) {
                Some(g) => g.0.push(part),
                None => groups.push((vec![part], list)),
            }
        }
        groups
    }
}

impl Plans {
    /// Every planned part with its file name, in a fixed order.
    pub fn all(&self) -> Vec<&PlannedPart> {
        let mut all = vec![&self.backbone, &self.ccm];
        for (_, s1, s2) in &self.branches {
            all.push(s1);
            all.push(s2);
        }
        all
    }

    /// The kernels tract selected for these plans on this machine.
    pub fn kernels(&self) -> KernelReport {
        use tract_onnx::prelude::tract_linalg::{isa, routines};
        let native = isa::native();
        let arch = native.arch().map_or_else(
            || "generic".to_string(),
            |a| format!("{a:?}").to_lowercase(),
        );
        let routines = routines::Func::ALL
            .iter()
            .filter_map(|&f| {
                routines::best_for(f, DatumType::F32, &native)
                    .map(|r| (format!("{f:?}"), r.name().to_string()))
            })
            .collect();
        let matmul = self
            .all()
            .into_iter()
            .map(|part| {
                let mut counts = std::collections::BTreeMap::<String, usize>::new();
                for node in part.plan.model().nodes() {
                    if let Some(op) =
                        node.op_as::<tract_onnx::tract_core::ops::matmul::optimized::OptMatMul>()
                    {
                        for mmm in &op.mmm {
                            *counts.entry(mmm.name().to_string()).or_default() += 1;
                        }
                    }
                    // statedrive's own products: their kernel by its ISA.
                    use crate::model::fast_ops::{AttentionOp, ConvChainOp, LinearOp};
                    let ours = node
                        .op_as::<ConvChainOp>()
                        .map(|o| o.kernel_name())
                        .or_else(|| node.op_as::<LinearOp>().map(|o| o.kernel_name()))
                        .or_else(|| node.op_as::<AttentionOp>().map(|o| o.kernel_name()));
                    if let Some(name) = ours {
                        *counts.entry(name).or_default() += 1;
                    }
                }
                (part.path.clone(), counts.into_iter().collect())
            })
            .collect();
        KernelReport {
            isa: format!("{arch} {} ({native:?})", native.nickname()),
            routines,
            matmul,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::KernelReport;

    #[test]
    fn parts_with_the_same_matmul_kernels_share_a_line_in_report_order() {
        let k = |list: &[(&str, usize)]| -> Vec<(String, usize)> {
            list.iter().map(|(n, c)| (n.to_string(), *c)).collect()
        };
        let report = KernelReport {
            isa: String::new(),
            routines: Vec::new(),
            matmul: vec![
                ("backbone.onnx".into(), k(&[("avx512_16x12", 5)])),
                (
                    "left/stage1.onnx".into(),
                    k(&[("avx512_16x12", 4), ("avx512_32x6", 8)]),
                ),
                ("ccm.onnx".into(), Vec::new()),
                (
                    "right/stage1.onnx".into(),
                    k(&[("avx512_16x12", 4), ("avx512_32x6", 8)]),
                ),
            ],
        };
        let groups = report.matmul_groups();
        assert_eq!(
            groups,
            vec![
                (vec!["backbone.onnx"], "avx512_16x12×5".to_string()),
                (
                    vec!["left/stage1.onnx", "right/stage1.onnx"],
                    "avx512_16x12×4 avx512_32x6×8".to_string()
                ),
                (vec!["ccm.onnx"], String::new()),
            ]
        );
    }
}
