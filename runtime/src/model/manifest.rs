//! `manifest.json`: parse the bundle's manifest and validate it against the
//! contract, before any file it names is opened.
//!
//! Owns the manifest's serde types and every structural rule: the format and
//! its version, the model sizes the runtime's buffers are built for, the
//! preprocessing, the state/CCM/stop/control orders, the command list, and,
//! for every file, its role, hash syntax and declared I/O. Parsing is pure
//! (`&str` in, validated [`Manifest`] out) so it can be fuzzed; it never
//! panics, and every error names the field that was wrong. The contract's
//! one written form is `runtime/manifest.schema.json`: `tests/schema.rs`
//! holds this parser to it (it refuses a manifest without exactly the
//! fields whose `x-required-by` names the runtime), as the exporter's test
//! holds its reader and writer.

use std::collections::BTreeMap;

use serde::Deserialize;

use crate::model::contract::{
    CCM_INPUT_ORDER, CONTROL_ORDER, Command, DIM, FORMAT, FORMAT_VERSION, IMAGE_HEIGHT,
    IMAGE_WIDTH, Role, STATE_ORDER, STOP_ORDER, part_io,
};

/// A manifest that cannot be used, with the field that was wrong.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ManifestError {
    /// Not JSON, or JSON of the wrong shape (serde names the field and line).
    #[error("not a valid manifest: {0}")]
    Syntax(String),
    /// A format this runtime does not read.
    #[error("field `{field}` is {found}; this runtime reads {expected}")]
    Unsupported {
        /// The field.
        field: &'static str,
        /// What the manifest says.
        found: String,
        /// What this runtime reads.
        expected: String,
    },
    /// A field whose value breaks the contract.
    #[error("field `{field}`: {problem}")]
    Field {
        /// The field, as a path (`files["left/stage1.onnx"].inputs`).
        field: String,
        /// What is wrong with it.
        problem: String,
    },
}

fn field(field: impl Into<String>, problem: impl Into<String>) -> ManifestError {
    ManifestError::Field {
        field: field.into(),
        problem: problem.into(),
    }
}

/// The model sizes the runtime checks (the rest of the config is kept as JSON).
#[derive(Debug, Clone, Deserialize)]
pub struct ModelInfo {
    /// Model input width (200).
    pub image_width: usize,
    /// Model input height (88).
    pub image_height: usize,
    /// Transformer width D.
    pub dim: usize,
    /// Encoder layers per stage.
    pub depth: usize,
    /// Attention heads.
    pub heads: usize,
    /// Width of one head.
    pub dim_head: usize,
    /// Encoder MLP width.
    pub mlp_dim: usize,
    /// Branches, in order.
    pub commands: Vec<String>,
    /// 2: a stop/go stage then a command stage; 1: the single-stage
    /// ablation, whose `stage1.onnx` is the token embedding alone (its stop
    /// output is zero and its attention uniform: the model has neither).
    /// Bundles written before the field existed are two-stage.
    #[serde(default = "two_stages")]
    pub stages: usize,
    /// The backbone's kernels, first layer first (where its tokens lie in
    /// the input: [`crate::model::contract::TokenGrid`]); the paper's when
    /// absent.
    #[serde(default = "paper_kernels")]
    pub conv_kernels: Vec<usize>,
    /// The backbone's strides.
    #[serde(default = "paper_strides")]
    pub conv_strides: Vec<usize>,
}

const fn two_stages() -> usize {
    2
}

fn paper_kernels() -> Vec<usize> {
    vec![5, 5, 5, 3, 3]
}

fn paper_strides() -> Vec<usize> {
    vec![2, 2, 2, 1, 1]
}

impl ModelInfo {
    /// Whether the model has the stop/go stage (its stop intentions and
    /// first attention map are the model's own).
    pub fn has_stop_stage(&self) -> bool {
        self.stages == 2
    }

    /// Where the backbone's tokens lie in the model's input (the paper's
    /// grid when the kernels and strides do not describe one).
    pub fn token_grid(&self) -> crate::model::contract::TokenGrid {
        crate::model::contract::TokenGrid::of_convs(&self.conv_kernels, &self.conv_strides)
            .unwrap_or(crate::model::contract::TokenGrid::PAPER)
    }
}

/// The resize step of the preprocessing.
#[derive(Debug, Clone, Deserialize)]
pub struct ResizeSpec {
    /// Only `area` is defined.
    pub method: String,
    /// Output width.
    pub width: usize,
    /// Output height.
    pub height: usize,
}

/// How a camera frame becomes the model's input (see `preprocess`).
#[derive(Debug, Clone, Deserialize)]
pub struct PreprocessingSpec {
    /// The frame size the crop box is given for, `[W, H]`.
    pub reference_size: [u32; 2],
    /// `[left, top, right, bottom]` in reference pixels, right/bottom exclusive.
    pub crop_box: [u32; 4],
    /// Resize method and size.
    pub resize: ResizeSpec,
    /// Factor applied to 0–255 values (1/255).
    pub scale: f32,
    /// `RGB`.
    pub channel_order: String,
    /// `NCHW`.
    pub layout: String,
    /// `float32`.
    pub dtype: String,
}

impl PreprocessingSpec {
    /// The paper's and COIL's preprocessing of CARLA100's 800 × 600 frames:
    /// crop `[0, 90, 800, 485]`, area resize to 200 × 88, scale 1/255, RGB,
    /// NCHW, float32.
    pub fn carla100() -> PreprocessingSpec {
        PreprocessingSpec {
            reference_size: [800, 600],
            crop_box: [0, 90, 800, 485],
            resize: ResizeSpec {
                method: "area".into(),
                width: crate::model::contract::IMAGE_WIDTH,
                height: crate::model::contract::IMAGE_HEIGHT,
            },
            scale: 1.0 / 255.0,
            channel_order: "RGB".into(),
            layout: "NCHW".into(),
            dtype: "float32".into(),
        }
    }

    /// The same preprocessing for frames it has already been applied to
    /// (the compact form: cropped and resized to the model's size): the
    /// whole frame, an identity resize, and only the scale left to apply.
    pub fn applied(&self) -> PreprocessingSpec {
        let side = |v: usize| u32::try_from(v).unwrap_or(0);
        let (w, h) = (side(self.resize.width), side(self.resize.height));
        PreprocessingSpec {
            reference_size: [w, h],
            crop_box: [0, 0, w, h],
            ..self.clone()
        }
    }
}

/// The state token's description.
#[derive(Debug, Clone, Deserialize)]
pub struct StateSpec {
    /// Scalars in input order.
    pub order: Vec<String>,
    /// Their units.
    pub units: Vec<String>,
}

/// The CCM's file and input order.
#[derive(Debug, Clone, Deserialize)]
pub struct CcmSpec {
    /// Relative path of the CCM part.
    pub file: String,
    /// Its inputs, in order.
    pub input_order: Vec<String>,
}

/// One branch: its command and its two stages.
#[derive(Debug, Clone, Deserialize)]
pub struct CommandSpec {
    /// `follow_lane`, `left`, `right` or `straight`.
    pub name: String,
    /// CARLA code 2–5.
    pub code: u8,
    /// Relative path of stage 1.
    pub stage1: String,
    /// Relative path of stage 2.
    pub stage2: String,
}

/// A tensor as the manifest declares it.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TensorDecl {
    /// Graph input/output name.
    pub name: String,
    /// Fixed shape.
    pub shape: Vec<usize>,
    /// `float32`.
    pub dtype: String,
}

/// One file of the bundle.
#[derive(Debug, Clone, Deserialize)]
pub struct FileSpec {
    /// `backbone`, `ccm`, `stage1` or `stage2`.
    pub role: String,
    /// The branch a stage belongs to.
    pub command: Option<String>,
    /// Lowercase hex sha256 of the file's bytes.
    pub sha256: String,
    /// File size.
    pub bytes: u64,
    /// Scalar parameters of the part (as counted by torch at export).
    pub parameters: u64,
    /// Graph inputs.
    pub inputs: Vec<TensorDecl>,
    /// Graph outputs.
    pub outputs: Vec<TensorDecl>,
}

/// A parsed, validated `manifest.json`.
#[derive(Debug, Clone, Deserialize)]
pub struct Manifest {
    /// `statedrive-bundle`.
    pub format: String,
    /// 1.
    pub format_version: u32,
    /// ONNX opset of every part.
    pub opset: i64,
    /// Model sizes.
    pub model: ModelInfo,
    /// Image preprocessing.
    pub preprocessing: PreprocessingSpec,
    /// State token.
    pub state: StateSpec,
    /// CCM.
    pub ccm: CcmSpec,
    /// Stop outputs' order.
    pub stop_order: Vec<String>,
    /// Control outputs' order.
    pub control_order: Vec<String>,
    /// Feature map `[H_f, W_f]`.
    pub feature_map: [usize; 2],
    /// Relative path of the backbone.
    pub backbone: String,
    /// Branches.
    pub commands: Vec<CommandSpec>,
    /// Every file, by relative path.
    pub files: BTreeMap<String, FileSpec>,
    /// Where the weights came from (seed or checkpoint, package versions).
    pub provenance: serde_json::Value,
}

/// One file the runtime will load: its path, role and branch.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PartRef {
    /// Relative path inside the bundle.
    pub path: String,
    /// What it is.
    pub role: Role,
    /// The branch, for stages.
    pub command: Option<Command>,
}

impl Manifest {
    /// Parse and validate a manifest's text.
    pub fn parse(text: &str) -> Result<Manifest, ManifestError> {
        // Check the format first, so that a future version gets a version
        // error rather than a confusing schema error.
        let head: serde_json::Value =
            serde_json::from_str(text).map_err(|e| ManifestError::Syntax(e.to_string()))?;
        match head.get("format").and_then(|v| v.as_str()) {
            Some(FORMAT) => {}
            other => {
                return Err(ManifestError::Unsupported {
                    field: "format",
                    found: format!("{other:?}"),
                    expected: format!("{FORMAT:?}"),
                });
            }
        }
        match head.get("format_version").and_then(|v| v.as_u64()) {
            Some(v) if v == u64::from(FORMAT_VERSION) => {}
            _ => {
                return Err(ManifestError::Unsupported {
                    field: "format_version",
                    found: head
                        .get("format_version")
                        .map_or("missing".into(), |v| v.to_string()),
                    expected: FORMAT_VERSION.to_string(),
                });
            }
        }
        // serde_path_to_error: a type error names the field it is in.
        let m: Manifest =
            serde_path_to_error::deserialize(head).map_err(|e| ManifestError::Field {
                field: e.path().to_string(),
                problem: e.inner().to_string(),
            })?;
        m.validate()?;
        Ok(m)
    }

    /// The branches, in manifest order, as typed commands.
    pub fn branch_commands(&self) -> impl Iterator<Item = Command> + '_ {
        self.commands
            .iter()
            .filter_map(|c| Command::from_name(&c.name))
    }

    /// Every file the runtime loads, in load order.
    pub fn parts(&self) -> Vec<PartRef> {
        let mut out = vec![
            PartRef {
                path: self.backbone.clone(),
                role: Role::Backbone,
                command: None,
            },
            PartRef {
                path: self.ccm.file.clone(),
                role: Role::Ccm,
                command: None,
            },
        ];
        for c in &self.commands {
            let command = Command::from_name(&c.name);
            out.push(PartRef {
                path: c.stage1.clone(),
                role: Role::Stage1,
                command,
            });
            out.push(PartRef {
                path: c.stage2.clone(),
                role: Role::Stage2,
                command,
            });
        }
        out
    }

    fn validate(&self) -> Result<(), ManifestError> {
        let m = &self.model;
        if (m.image_width, m.image_height) != (IMAGE_WIDTH, IMAGE_HEIGHT) {
            return Err(field(
                "model.image_width/image_height",
                format!(
                    "{}x{}; this runtime is built for {IMAGE_WIDTH}x{IMAGE_HEIGHT}",
                    m.image_width, m.image_height
                ),
            ));
        }
        if m.dim != DIM {
            return Err(field(
                "model.dim",
                format!("{}; this runtime is built for {DIM}", m.dim),
            ));
        }
        if !(1..=2).contains(&m.stages) {
            return Err(field(
                "model.stages",
                format!("{}; expected 1 (single stage) or 2", m.stages),
            ));
        }
        // The exporter's ranges (`statedrive_export.config.INT_RANGES`): the
        // two sides refuse the same manifests.
        for (name, v, hi) in [
            ("model.depth", m.depth, 32),
            ("model.heads", m.heads, 32),
            ("model.dim_head", m.dim_head, 512),
            ("model.mlp_dim", m.mlp_dim, 8192),
        ] {
            if !(1..=hi).contains(&v) {
                return Err(field(name, format!("{v} is outside [1, {hi}]")));
            }
        }
        // Provenance is informative, but typed as the exporter's `verify`
        // reads it.
        let prov = &self.provenance;
        if !prov.is_object() {
            return Err(field("provenance", "not an object"));
        }
        let source = prov.get("source").and_then(|v| v.as_str());
        if source == Some("init")
            && let Some(seed) = prov.get("seed")
            && seed.as_u64().is_none_or(|s| s > u64::from(u32::MAX))
        {
            return Err(field(
                "provenance.seed",
                format!("{seed}, expected an integer in 0..{}", u32::MAX),
            ));
        }
        if source == Some("checkpoint") && prov.get("checkpoint").is_some_and(|c| !c.is_string()) {
            return Err(field("provenance.checkpoint", "expected a path"));
        }
        // The layout is fixed: a part's path follows from its role.
        for (name, got, want) in [
            (
                "backbone",
                self.backbone.clone(),
                "backbone.onnx".to_string(),
            ),
            ("ccm.file", self.ccm.file.clone(), "ccm.onnx".to_string()),
        ] {
            if got != want {
                return Err(field(name, format!("{got:?}, expected {want:?}")));
            }
        }
        if self.feature_map != [4, 18] {
            return Err(field(
                "feature_map",
                format!("{:?}; this runtime is built for [4, 18]", self.feature_map),
            ));
        }
        self.validate_preprocessing()?;
        check_order("state.order", &self.state.order, &STATE_ORDER)?;
        check_order("ccm.input_order", &self.ccm.input_order, &CCM_INPUT_ORDER)?;
        check_order("stop_order", &self.stop_order, &STOP_ORDER)?;
        check_order("control_order", &self.control_order, &CONTROL_ORDER)?;
        if self.state.units.first().map(String::as_str) != Some("m/s") {
            return Err(field("state.units", "speed must be in m/s"));
        }
        if self.commands.is_empty() {
            return Err(field("commands", "no branch"));
        }
        let mut seen = Vec::with_capacity(self.commands.len());
        for (i, c) in self.commands.iter().enumerate() {
            let Some(command) = Command::from_name(&c.name) else {
                return Err(field(
                    format!("commands[{i}].name"),
                    format!("unknown command {:?}", c.name),
                ));
            };
            if c.code != command.code() {
                return Err(field(
                    format!("commands[{i}].code"),
                    format!("{} for {}, expected {}", c.code, c.name, command.code()),
                ));
            }
            if seen.contains(&command) {
                return Err(field(
                    format!("commands[{i}].name"),
                    format!("{} listed twice", c.name),
                ));
            }
            seen.push(command);
            for (stage, got) in [("stage1", &c.stage1), ("stage2", &c.stage2)] {
                let want = format!("{}/{stage}.onnx", c.name);
                if *got != want {
                    return Err(field(
                        format!("commands[{i}].{stage}"),
                        format!("{got:?}, expected {want:?}"),
                    ));
                }
            }
        }
        let names: Vec<&str> = self.commands.iter().map(|c| c.name.as_str()).collect();
        if m.commands
            .iter()
            .map(String::as_str)
            .ne(names.iter().copied())
        {
            return Err(field(
                "model.commands",
                format!("{:?} differs from `commands` {names:?}", m.commands),
            ));
        }
        let parts = self.parts();
        for part in &parts {
            check_relative(&part.path)?;
        }
        let expected: Vec<&str> = parts.iter().map(|p| p.path.as_str()).collect();
        for name in self.files.keys() {
            if !expected.contains(&name.as_str()) {
                return Err(field(
                    format!("files[{name:?}]"),
                    "not a part of this bundle",
                ));
            }
        }
        for part in &parts {
            let where_ = format!("files[{:?}]", part.path);
            let Some(f) = self.files.get(&part.path) else {
                return Err(field(where_, "missing"));
            };
            if f.role != part.role.name() {
                return Err(field(
                    format!("{where_}.role"),
                    format!("{:?}, expected {:?}", f.role, part.role.name()),
                ));
            }
            let want_cmd = part.command.map(|c| c.name().to_string());
            if f.command != want_cmd {
                return Err(field(
                    format!("{where_}.command"),
                    format!("{:?}, expected {:?}", f.command, want_cmd),
                ));
            }
            if f.sha256.len() != 64
                || !f
                    .sha256
                    .bytes()
                    .all(|b| b.is_ascii_digit() || (b'a'..=b'f').contains(&b))
            {
                return Err(field(
                    format!("{where_}.sha256"),
                    "not 64 lowercase hex digits",
                ));
            }
            let (ins, outs) = part_io(part.role);
            check_decls(&format!("{where_}.inputs"), &f.inputs, ins)?;
            check_decls(&format!("{where_}.outputs"), &f.outputs, outs)?;
        }
        Ok(())
    }

    fn validate_preprocessing(&self) -> Result<(), ManifestError> {
        let p = &self.preprocessing;
        if p.resize.method != "area" {
            return Err(field(
                "preprocessing.resize.method",
                format!("{:?}; only \"area\" is defined", p.resize.method),
            ));
        }
        if (p.resize.width, p.resize.height) != (IMAGE_WIDTH, IMAGE_HEIGHT) {
            return Err(field(
                "preprocessing.resize",
                format!(
                    "{}x{}, the model takes {IMAGE_WIDTH}x{IMAGE_HEIGHT}",
                    p.resize.width, p.resize.height
                ),
            ));
        }
        let [rw, rh] = p.reference_size;
        let [l, t, r, b] = p.crop_box;
        if rw == 0 || rh == 0 || l >= r || t >= b || r > rw || b > rh {
            return Err(field(
                "preprocessing.crop_box",
                format!(
                    "{:?} is empty or outside the reference size {rw}x{rh}",
                    p.crop_box
                ),
            ));
        }
        // No hash covers the manifest: the fields that drive preprocessing
        // are checked by value. The paper's (and the exporter's) only scale
        // is 1/255.
        let off = (f64::from(p.scale) - 1.0 / 255.0).abs();
        if off.is_nan() || off > 1e-9 {
            return Err(field(
                "preprocessing.scale",
                format!("{}; only 1/255 is defined", p.scale),
            ));
        }
        for (name, got, want) in [
            ("preprocessing.channel_order", &p.channel_order, "RGB"),
            ("preprocessing.layout", &p.layout, "NCHW"),
            ("preprocessing.dtype", &p.dtype, "float32"),
        ] {
            if got != want {
                return Err(field(name, format!("{got:?}, expected {want:?}")));
            }
        }
        Ok(())
    }
}

fn check_order(name: &str, got: &[String], want: &[&str]) -> Result<(), ManifestError> {
    if got.iter().map(String::as_str).ne(want.iter().copied()) {
        return Err(field(name, format!("{got:?}, expected {want:?}")));
    }
    Ok(())
}

fn check_relative(path: &str) -> Result<(), ManifestError> {
    let p = std::path::Path::new(path);
    let ok = !path.is_empty()
        && p.components()
            .all(|c| matches!(c, std::path::Component::Normal(_)));
    if ok {
        Ok(())
    } else {
        Err(field(
            format!("files[{path:?}]"),
            "must be a relative path inside the bundle",
        ))
    }
}

fn check_decls(
    where_: &str,
    got: &[TensorDecl],
    want: &[crate::model::contract::TensorSpec],
) -> Result<(), ManifestError> {
    let same = got.len() == want.len()
        && got
            .iter()
            .zip(want)
            .all(|(g, w)| g.name == w.name && g.shape == w.shape && g.dtype == "float32");
    if same {
        Ok(())
    } else {
        let want: Vec<String> = want
            .iter()
            .map(|w| format!("{} {:?} float32", w.name, w.shape))
            .collect();
        let got: Vec<String> = got
            .iter()
            .map(|g| format!("{} {:?} {}", g.name, g.shape, g.dtype))
            .collect();
        Err(field(
            where_,
            format!("{got:?}, the contract says {want:?}"),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::{Value, json};

    fn decls(specs: &[crate::model::contract::TensorSpec]) -> Value {
        specs
            .iter()
            .map(|s| json!({"name": s.name, "shape": s.shape, "dtype": "float32"}))
            .collect()
    }

    /// A valid manifest built from the contract, as the exporter writes it.
    fn valid() -> Value {
        let mut files = serde_json::Map::new();
        let mut entry = |path: String, role: Role, command: Option<&str>| {
            let (ins, outs) = part_io(role);
            files.insert(
                path,
                json!({"role": role.name(), "command": command, "sha256": "ab".repeat(32),
                       "bytes": 10, "parameters": 5, "inputs": decls(ins), "outputs": decls(outs)}),
            );
        };
        entry("backbone.onnx".into(), Role::Backbone, None);
        entry("ccm.onnx".into(), Role::Ccm, None);
        let mut commands = Vec::new();
        for c in Command::ALL {
            entry(
                format!("{}/stage1.onnx", c.name()),
                Role::Stage1,
                Some(c.name()),
            );
            entry(
                format!("{}/stage2.onnx", c.name()),
                Role::Stage2,
                Some(c.name()),
            );
            commands.push(json!({"name": c.name(), "code": c.code(),
                "stage1": format!("{}/stage1.onnx", c.name()), "stage2": format!("{}/stage2.onnx", c.name())}));
        }
        json!({
            "format": "statedrive-bundle", "format_version": 1, "opset": 18,
            "model": {"image_width": 200, "image_height": 88, "dim": 64, "depth": 4, "heads": 3,
                      "dim_head": 64, "mlp_dim": 128, "commands": ["follow_lane", "left", "right", "straight"]},
            "preprocessing": {"reference_size": [800, 600], "crop_box": [0, 90, 800, 485],
                "resize": {"method": "area", "width": 200, "height": 88}, "scale": 1.0 / 255.0,
                "channel_order": "RGB", "layout": "NCHW", "dtype": "float32"},
            "state": {"order": ["speed", "steer", "throttle", "brake"], "units": ["m/s", "1", "1", "1"]},
            "ccm": {"file": "ccm.onnx", "input_order": ["steer", "throttle", "brake", "speed"]},
            "stop_order": ["traffic_light", "pedestrian", "vehicle"],
            "control_order": ["steer", "throttle", "brake"],
            "feature_map": [4, 18],
            "backbone": "backbone.onnx",
            "commands": commands,
            "files": files,
            "provenance": {"source": "init", "seed": 0},
        })
    }

    fn parse(v: &Value) -> Result<Manifest, ManifestError> {
        Manifest::parse(&v.to_string())
    }

    fn field_of(e: ManifestError) -> String {
        match e {
            ManifestError::Field { field, .. } => field,
            ManifestError::Unsupported { field, .. } => field.to_string(),
            ManifestError::Syntax(s) => s,
        }
    }

    #[test]
    fn the_exporters_layout_parses() {
        let m = parse(&valid()).unwrap();
        assert_eq!(m.parts().len(), 10);
        assert_eq!(m.branch_commands().collect::<Vec<_>>(), Command::ALL);
    }

    #[test]
    fn each_broken_field_is_named() {
        type Edit = Box<dyn Fn(&mut Value)>;
        let cases: Vec<(&str, Edit)> = vec![
            ("format", Box::new(|m| m["format"] = json!("onnx-zip"))),
            (
                "format_version",
                Box::new(|m| m["format_version"] = json!(2)),
            ),
            (
                "format_version",
                Box::new(|m| m["format_version"] = json!("1")),
            ),
            (
                "model.image_width/image_height",
                Box::new(|m| m["model"]["image_width"] = json!(320)),
            ),
            (
                "feature_map",
                Box::new(|m| m["feature_map"] = json!([5, 18])),
            ),
            ("model.dim", Box::new(|m| m["model"]["dim"] = json!(32))),
            (
                "model.stages",
                Box::new(|m| m["model"]["stages"] = json!(3)),
            ),
            (
                "model.mlp_dim",
                Box::new(|m| m["model"]["mlp_dim"] = json!(2_000_000)),
            ),
            ("provenance", Box::new(|m| m["provenance"] = json!("init"))),
            ("backbone", Box::new(|m| m["backbone"] = json!("bb.onnx"))),
            (
                "commands[0].stage2",
                Box::new(|m| m["commands"][0]["stage2"] = json!("x/stage2.onnx")),
            ),
            (
                "preprocessing.resize.method",
                Box::new(|m| m["preprocessing"]["resize"]["method"] = json!("bilinear")),
            ),
            (
                "preprocessing.crop_box",
                Box::new(|m| m["preprocessing"]["crop_box"] = json!([0, 500, 800, 485])),
            ),
            (
                "preprocessing.scale",
                Box::new(|m| m["preprocessing"]["scale"] = json!(-1.0)),
            ),
            (
                "preprocessing.layout",
                Box::new(|m| m["preprocessing"]["layout"] = json!("NHWC")),
            ),
            (
                "state.order",
                Box::new(|m| m["state"]["order"] = json!(["steer", "speed", "throttle", "brake"])),
            ),
            (
                "state.units",
                Box::new(|m| m["state"]["units"][0] = json!("km/h")),
            ),
            (
                "ccm.input_order",
                Box::new(|m| m["ccm"]["input_order"][3] = json!("accel")),
            ),
            (
                "commands[1].code",
                Box::new(|m| m["commands"][1]["code"] = json!(7)),
            ),
            (
                "commands[2].name",
                Box::new(|m| m["commands"][2]["name"] = json!("u_turn")),
            ),
            (
                r#"files["left/stage2.onnx"]"#,
                Box::new(|m| {
                    m["files"]
                        .as_object_mut()
                        .unwrap()
                        .remove("left/stage2.onnx");
                }),
            ),
            (
                r#"files["extra.onnx"]"#,
                Box::new(|m| {
                    let e = m["files"]["ccm.onnx"].clone();
                    m["files"]["extra.onnx"] = e;
                }),
            ),
            (
                r#"files["ccm.onnx"].sha256"#,
                Box::new(|m| m["files"]["ccm.onnx"]["sha256"] = json!("ABC")),
            ),
            (
                r#"files["ccm.onnx"].role"#,
                Box::new(|m| m["files"]["ccm.onnx"]["role"] = json!("stage1")),
            ),
            (
                r#"files["right/stage1.onnx"].command"#,
                Box::new(|m| m["files"]["right/stage1.onnx"]["command"] = json!("left")),
            ),
            (
                r#"files["backbone.onnx"].inputs"#,
                Box::new(|m| {
                    m["files"]["backbone.onnx"]["inputs"][0]["shape"] = json!([1, 3, 88, 201])
                }),
            ),
            (
                r#"files["left/stage1.onnx"].outputs"#,
                Box::new(|m| {
                    m["files"]["left/stage1.onnx"]["outputs"][0]["name"] = json!("sequence")
                }),
            ),
            (
                // The layout is fixed: refused by its field before any path check.
                "backbone",
                Box::new(|m| m["backbone"] = json!("../../etc/passwd")),
            ),
        ];
        for (want, edit) in cases {
            let mut m = valid();
            edit(&mut m);
            let got = field_of(parse(&m).unwrap_err());
            assert!(
                got.contains(want),
                "expected an error naming {want}, got {got}"
            );
        }
    }

    #[test]
    fn missing_fields_and_garbage_are_syntax_errors_naming_the_field() {
        let mut m = valid();
        m["files"]["ccm.onnx"]
            .as_object_mut()
            .unwrap()
            .remove("sha256");
        let e = parse(&m).unwrap_err().to_string();
        assert!(e.contains("sha256"), "{e}");
        for text in ["", "[]", "{", "null", "{\"format\": 3}", "\u{0}"] {
            assert!(Manifest::parse(text).is_err(), "{text:?} parsed");
        }
    }

    /// Every JSON pointer of a value's leaves and inner nodes.
    fn pointers(v: &Value, at: String, out: &mut Vec<String>) {
        out.push(at.clone());
        match v {
            Value::Object(m) => {
                for (k, c) in m {
                    pointers(
                        c,
                        format!("{at}/{}", k.replace('~', "~0").replace('/', "~1")),
                        out,
                    );
                }
            }
            Value::Array(a) => {
                for (i, c) in a.iter().enumerate() {
                    pointers(c, format!("{at}/{i}"), out);
                }
            }
            _ => {}
        }
    }

    fn arb_json() -> impl proptest::strategy::Strategy<Value = Value> {
        use proptest::prelude::*;
        prop_oneof![
            Just(Value::Null),
            any::<bool>().prop_map(Value::from),
            any::<i64>().prop_map(Value::from),
            any::<u64>().prop_map(Value::from),
            any::<f64>()
                .prop_map(|f| serde_json::Number::from_f64(f).map_or(Value::Null, Value::Number)),
            ".{0,12}".prop_map(Value::from),
            proptest::collection::vec(any::<u32>().prop_map(Value::from), 0..6)
                .prop_map(Value::from),
            Just(json!({})),
        ]
    }

    proptest::proptest! {
        #[test]
        fn parse_never_panics_on_arbitrary_text(text in ".{0,400}") {
            let _ = Manifest::parse(&text);
        }

        #[test]
        fn parse_never_panics_on_mutated_manifests(pick in proptest::prelude::any::<usize>(), value in arb_json()) {
            let mut m = valid();
            let mut all = Vec::new();
            pointers(&m, String::new(), &mut all);
            let at = &all[pick % all.len()];
            if at.is_empty() {
                m = value;
            } else if let Some(slot) = m.pointer_mut(at) {
                *slot = value;
            }
            if let Ok(parsed) = parse(&m) {
                // Whatever survives validation still describes all ten parts.
                proptest::prop_assert_eq!(parsed.parts().len(), 10);
            }
        }
    }
}
