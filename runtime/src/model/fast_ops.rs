//! statedrive's own implementations of the ops tract runs slowly on this
//! model, plugged into tract without forking it: the maths of
//! [`crate::model::kernels`] behind tract's op traits.
//!
//! Three ops, each switchable for side-by-side measurement ([`FastOps`]):
//!
//! - **ELU**: registered for the ONNX `Elu` node through
//!   `Onnx::op_register`, as one in-place element-wise op, where tract
//!   expands it into `LT`, `Exp`, `Sub` and `Iff` over a boolean tensor;
//! - **Softmax**: after tract has optimised a part, each of its softmax
//!   nodes over the last axis of an f32 tensor (the attention rows) is
//!   swapped for [`RowSoftmax`], a fused single-row kernel. Swapping after
//!   optimisation, not at load, leaves tract's axis rewrites (which move the
//!   softmax between `[3, 73, 73]` and `[1, 3, 73, 73]`) as they were; a
//!   softmax over another axis keeps tract's op;
//! - **Conv**: before tract optimises a part, each chain of unpadded f32
//!   NCHW convolutions with constant weights (the backbone's five), with
//!   the ELU after each where our ELU op is there, is swapped for one
//!   [`ConvChainOp`] ([`crate::model::conv`]: direct, register-blocked,
//!   NHWC inside). Swapping before optimisation keeps tract from lowering
//!   them to im2col and a matrix product; a convolution of another kind
//!   (padded, dilated, grouped, quantised, weights not constant) keeps
//!   tract's op. Its buffers and its output tensor are made once per
//!   session (the op's state) and reused every frame.
//!
//! Start-up only (building the framework, rewriting a model). The ops' eval
//! runs on the tick: in place on the tensor tract hands over (ELU,
//! softmax) or into the session's own buffers (conv), no allocation, no
//! clock, no I/O, no panic (errors are `TractResult`s).

use tract_hir::internal::{ElementWiseIntoHir, InferenceOp};
use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::element_wise::{ElementWiseMiniOp, ElementWiseOp};
use tract_onnx::tract_core::ops::nn::{Softmax, SoftmaxKind};

use std::sync::Arc;

use tract_onnx::tract_core::ops::cnn::{Conv, KernelFormat, PaddingSpec};
use tract_onnx::tract_core::ops::nn::DataFormat;

use crate::model::conv::{ChainScratch, ConvChain, ConvSpec};
use crate::model::kernels::{self, Isa};

/// Which of statedrive's ops a plan uses; the default is all of them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FastOps {
    /// ELU as one fused element-wise op.
    pub elu: bool,
    /// Softmax over the last axis as one fused row kernel.
    pub softmax: bool,
    /// Chains of convolutions (and their ELUs) as one direct-convolution op.
    pub conv: bool,
}

impl Default for FastOps {
    fn default() -> FastOps {
        FastOps::ALL
    }
}

impl FastOps {
    /// Every op statedrive implements.
    pub const ALL: FastOps = FastOps {
        elu: true,
        softmax: true,
        conv: true,
    };
    /// tract's own ops only (what the plan was before these existed).
    pub const NONE: FastOps = FastOps {
        elu: false,
        softmax: false,
        conv: false,
    };

    /// Parse a comma-separated list: `all`, `none`, or any of `elu`,
    /// `softmax`, `conv`.
    pub fn parse(s: &str) -> Result<FastOps, String> {
        let mut ops = FastOps::NONE;
        for word in s.split(',').map(str::trim).filter(|w| !w.is_empty()) {
            match word {
                "all" => ops = FastOps::ALL,
                "none" => {}
                "elu" => ops.elu = true,
                "softmax" => ops.softmax = true,
                "conv" => ops.conv = true,
                other => {
                    return Err(format!(
                        "unknown op {other:?}: the ops are elu, softmax, conv (or all, none)"
                    ));
                }
            }
        }
        Ok(ops)
    }

    /// The list [`FastOps::parse`] reads back.
    pub fn name(self) -> String {
        if self == FastOps::ALL {
            return "all".into();
        }
        let on: Vec<&str> = [
            (self.elu, "elu"),
            (self.softmax, "softmax"),
            (self.conv, "conv"),
        ]
        .into_iter()
        .filter_map(|(on, name)| on.then_some(name))
        .collect();
        if on.is_empty() {
            "none".into()
        } else {
            on.join(",")
        }
    }

    /// tract's ONNX framework with these ops registered.
    pub fn framework(self) -> tract_onnx::Onnx {
        let mut onnx = tract_onnx::onnx();
        if self.elu {
            onnx.op_register.insert("Elu", elu_builder);
        }
        onnx
    }

    /// Swap each chain of convolutions of the decluttered (not yet
    /// optimised) model for one [`ConvChainOp`] (when `conv` is on); how
    /// many convolutions were swapped.
    pub fn rewrite_decluttered(self, model: &mut TypedModel) -> TractResult<usize> {
        if !self.conv {
            return Ok(0);
        }
        let isa = Isa::detect();
        let mut swapped = 0;
        let mut taken = vec![false; model.nodes().len()];
        for id in model.eval_order()? {
            if taken.get(id).copied().unwrap_or(true) {
                continue;
            }
            let Some(first) = conv_spec(model, id)? else {
                continue;
            };
            // Follow the chain: conv, its ELU if ours follows, the next conv.
            let input = model.node(id).inputs[0];
            let Some([_, c, h, w]) = concrete4(model.outlet_fact(input)?) else {
                continue;
            };
            let mut specs = vec![first];
            let mut nodes = vec![id];
            let mut end = id;
            loop {
                if let Some(next) = sole_successor(model, end)
                    && let Some(alpha) = our_elu(model, next)
                    && let Some(last) = specs.last_mut()
                    && last.elu.is_none()
                {
                    last.elu = Some(alpha);
                    nodes.push(next);
                    end = next;
                    continue;
                }
                if let Some(next) = sole_successor(model, end)
                    && model.node(next).inputs.first() == Some(&OutletId::new(end, 0))
                    && let Some(spec) = conv_spec(model, next)?
                {
                    specs.push(spec);
                    nodes.push(next);
                    end = next;
                    continue;
                }
                break;
            }
            let Ok(chain) = ConvChain::new(&specs, c, h, w) else {
                continue;
            };
            let [oc, oh, ow] = chain.output_shape();
            let want = model.outlet_fact(OutletId::new(end, 0))?;
            if concrete4(want) != Some([1, oc, oh, ow]) {
                continue;
            }
            for n in &nodes {
                if let Some(t) = taken.get_mut(*n) {
                    *t = true;
                }
            }
            let op = ConvChainOp {
                chain: Arc::new(chain),
                isa,
                shape: [1, oc, oh, ow],
            };
            let mut patch = TypedModelPatch::new("statedrive conv chain");
            let tap = patch.tap_model(model, input)?;
            let name = format!("{}.statedrive_chain", model.node(id).name);
            let out = patch.wire_node(name, op, &[tap])?[0];
            patch.shunt_outside(model, OutletId::new(end, 0), out)?;
            patch.apply(model)?;
            swapped += specs.len();
        }
        Ok(swapped)
    }

    /// Swap the optimised model's last-axis f32 softmax nodes for
    /// [`RowSoftmax`] (when `softmax` is on); how many were swapped.
    pub fn rewrite(self, model: &mut TypedModel) -> TractResult<usize> {
        if !self.softmax {
            return Ok(0);
        }
        let isa = Isa::detect();
        let mut swapped = 0;
        for id in 0..model.nodes().len() {
            let node = model.node(id);
            let Some(sm) = node.op_as::<Softmax>() else {
                continue;
            };
            let fact = model.outlet_fact(OutletId::new(id, 0))?;
            let rank = fact.rank();
            if sm.kind == SoftmaxKind::Softmax
                && sm.quant_output_dt.is_none()
                && fact.datum_type == f32::datum_type()
                && rank > 0
                && *sm.axes == [rank - 1]
            {
                let op = RowSoftmax {
                    isa,
                    tract: sm.clone(),
                };
                model.node_mut(id).op = Box::new(op);
                swapped += 1;
            }
        }
        Ok(swapped)
    }
}

fn elu_builder(
    _ctx: &tract_onnx::model::ParsingContext,
    node: &tract_onnx::pb::NodeProto,
) -> TractResult<(Box<dyn InferenceOp>, Vec<String>)> {
    let alpha: f32 = node.get_attr_opt("alpha")?.unwrap_or(1.0);
    let op = ElementWiseOp(
        Box::new(FusedElu {
            alpha_bits: alpha.to_bits(),
            isa: Isa::detect(),
        }),
        None,
    );
    Ok((op.into_hir(), vec![]))
}

/// ELU as one in-place pass ([`kernels::elu`]).
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct FusedElu {
    /// α's bits (an op must be `Eq`; f32 is not).
    alpha_bits: u32,
    isa: Isa,
}

impl ElementWiseMiniOp for FusedElu {
    fn name(&self) -> String {
        "StatedriveElu".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!(
            "alpha: {}, kernel: {}",
            f32::from_bits(self.alpha_bits),
            self.isa.name()
        )])
    }

    fn eval_in_place(&self, t: &mut Tensor, _out_dt: Option<DatumType>) -> TractResult<()> {
        let alpha = f32::from_bits(self.alpha_bits);
        let dt = t.datum_type();
        let mut plain = t.try_as_plain_ram_mut()?;
        if dt == f32::datum_type() {
            kernels::elu(self.isa, plain.as_slice_mut::<f32>()?, alpha);
        } else if dt == f64::datum_type() {
            let alpha = f64::from(alpha);
            for x in plain.as_slice_mut::<f64>()? {
                if *x <= 0.0 {
                    *x = alpha * x.exp_m1();
                }
            }
        } else {
            bail!("Elu: statedrive's kernel takes f32 or f64 tensors, this one is {dt:?}");
        }
        Ok(())
    }
}

/// Softmax over the last axis of an f32 tensor, one row at a time, fused
/// ([`kernels::softmax_rows`]). Keeps tract's op for a tensor whose layout
/// is not plain row-major (never seen in these models).
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct RowSoftmax {
    isa: Isa,
    tract: Softmax,
}

impl Op for RowSoftmax {
    fn name(&self) -> StaticName {
        "StatedriveSoftmax".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!("last axis, kernel: {}", self.isa.name())])
    }

    op_as_typed_op!();
}

impl EvalOp for RowSoftmax {
    op_out_of_plan!();

    fn eval(&self, ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let input = args_1!(inputs);
        if input.datum_type() != f32::datum_type()
            || input.strides() != &*Tensor::natural_strides(input.shape())
        {
            return self.tract.eval(ctx, tvec!(input));
        }
        let row = input.shape().last().copied().unwrap_or(0);
        let mut t = input.into_tensor();
        {
            let mut plain = t.try_as_plain_ram_mut()?;
            kernels::softmax_rows(self.isa, plain.as_slice_mut::<f32>()?, row);
        }
        Ok(tvec!(t.into_tvalue()))
    }
}

impl TypedOp for RowSoftmax {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        self.tract.output_facts(inputs)
    }

    as_op!();
}

/// A fixed 4-D shape.
fn concrete4(fact: &TypedFact) -> Option<[usize; 4]> {
    let d = fact.shape.as_concrete()?;
    (fact.datum_type == f32::datum_type() && d.len() == 4).then(|| [d[0], d[1], d[2], d[3]])
}

/// The only node reading `id`'s only output, unless that output is also
/// the model's.
fn sole_successor(model: &TypedModel, id: usize) -> Option<usize> {
    let node = model.node(id);
    let outlet = OutletId::new(id, 0);
    if node.outputs.len() != 1 || model.output_outlets().ok()?.contains(&outlet) {
        return None;
    }
    match &*node.outputs[0].successors {
        [one] => Some(one.node),
        _ => None,
    }
}

/// α, if node `id` is statedrive's ELU.
fn our_elu(model: &TypedModel, id: usize) -> Option<f32> {
    let op = model.node(id).op_as::<ElementWiseOp>()?;
    let elu = op.0.downcast_ref::<FusedElu>()?;
    Some(f32::from_bits(elu.alpha_bits))
}

/// The convolution at node `id` as [`ConvSpec`], if it is one the chain
/// computes: f32, NCHW, batch 1, OIHW constant weights and bias, one
/// group, no padding, no dilation, the same stride both ways.
fn conv_spec(model: &TypedModel, id: usize) -> TractResult<Option<ConvSpec>> {
    let node = model.node(id);
    let Some(conv) = node.op_as::<Conv>() else {
        return Ok(None);
    };
    let ps = &conv.pool_spec;
    let ones = |v: &Option<TVec<usize>>| v.as_ref().is_none_or(|v| v.iter().all(|x| *x == 1));
    let strides: TVec<usize> = ps.strides.clone().unwrap_or_else(|| tvec![1, 1]);
    let unpadded = match &ps.padding {
        PaddingSpec::Valid => true,
        PaddingSpec::Explicit(b, a) => b.iter().chain(a.iter()).all(|p| *p == 0),
        _ => false,
    };
    if ps.data_format != DataFormat::NCHW
        || conv.kernel_fmt != KernelFormat::OIHW
        || conv.group != 1
        || conv.q_params.is_some()
        || ps.kernel_shape.len() != 2
        || !ones(&ps.dilations)
        || strides.len() != 2
        || strides[0] != strides[1]
        || !unpadded
        || node.inputs.len() != 3
    {
        return Ok(None);
    }
    let Some([1, _, _, _]) = concrete4(model.outlet_fact(node.inputs[0])?) else {
        return Ok(None);
    };
    let (Some(kernel), Some(bias)) = (
        model.outlet_fact(node.inputs[1])?.konst.clone(),
        model.outlet_fact(node.inputs[2])?.konst.clone(),
    ) else {
        return Ok(None);
    };
    let (c_out, c_in) = (ps.output_channels, ps.input_channels);
    let (kh, kw) = (ps.kernel_shape[0], ps.kernel_shape[1]);
    if kernel.datum_type() != f32::datum_type()
        || bias.datum_type() != f32::datum_type()
        || kernel.shape() != [c_out, c_in, kh, kw]
        || bias.len() != c_out
    {
        return Ok(None);
    }
    let plain = |t: &Tensor| -> TractResult<Vec<f32>> {
        Ok(t.try_as_plain_ram()?.as_slice::<f32>()?.to_vec())
    };
    Ok(Some(ConvSpec {
        weight: plain(&kernel)?,
        bias: plain(&bias)?,
        c_out,
        c_in,
        kh,
        kw,
        stride: strides[0],
        elu: None,
    }))
}

/// A chain of convolutions (with their ELUs) as one op: [`ConvChain`] on
/// an NCHW f32 tensor of batch 1.
#[derive(Debug, Clone)]
pub struct ConvChainOp {
    chain: Arc<ConvChain>,
    isa: Isa,
    shape: [usize; 4],
}

impl PartialEq for ConvChainOp {
    fn eq(&self, other: &ConvChainOp) -> bool {
        self.isa == other.isa && self.shape == other.shape && self.chain == other.chain
    }
}

/// Weights are compared as floats: a weight that is NaN makes two chains
/// unequal, which only costs tract a merge it would not do anyway.
impl Eq for ConvChainOp {}

impl Op for ConvChainOp {
    fn name(&self) -> StaticName {
        "StatedriveConv".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!(
            "{}; kernel: {}",
            self.chain.describe(),
            self.isa.name()
        )])
    }

    op_as_typed_op!();
}

impl ConvChainOp {
    /// Its kernel's name in the kernel report: `statedrive_conv_<isa>`.
    pub fn kernel_name(&self) -> String {
        format!("statedrive_conv_{}", self.isa.name().replace('+', "_"))
    }

    fn compute(
        &self,
        scratch: &mut ChainScratch,
        input: &Tensor,
        out: &mut Tensor,
    ) -> TractResult<()> {
        let input = input.try_as_plain_ram()?;
        let mut plain = out.try_as_plain_ram_mut()?;
        self.chain
            .run(
                self.isa,
                scratch,
                input.as_slice::<f32>()?,
                plain.as_slice_mut::<f32>()?,
            )
            .map_err(|e| format_err!("{e}"))
    }
}

impl EvalOp for ConvChainOp {
    op_out_of_plan!();

    /// Outside a plan (or a plan without state): fresh buffers.
    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let input = args_1!(inputs);
        let mut scratch = self.chain.scratch();
        let mut out = Tensor::zero::<f32>(&self.shape)?;
        self.compute(&mut scratch, &input, &mut out)?;
        Ok(tvec!(out.into_tvalue()))
    }

    fn state(&self, _ctx: &EvalContext) -> TractResult<Option<Box<dyn OpState>>> {
        Ok(Some(Box::new(ConvChainState {
            scratch: self.chain.scratch(),
            out: Arc::new(Tensor::zero::<f32>(&self.shape)?),
        })))
    }
}

/// A session's buffers for one [`ConvChainOp`], and its output tensor,
/// handed to tract as a shared value and refilled in place next frame
/// once tract has let go of it (a new one only if it has not).
#[derive(Debug, Clone)]
struct ConvChainState {
    scratch: ChainScratch,
    out: Arc<Tensor>,
}

impl OpState for ConvChainState {
    fn eval(
        &mut self,
        _ctx: &EvalContext,
        op: &dyn Op,
        inputs: TVec<TValue>,
    ) -> TractResult<TVec<TValue>> {
        let Some(op) = op.downcast_ref::<ConvChainOp>() else {
            bail!("StatedriveConv state given another op: {}", op.name());
        };
        let input = args_1!(inputs);
        if Arc::get_mut(&mut self.out).is_none() {
            self.out = Arc::new(Tensor::zero::<f32>(&op.shape)?);
        }
        let Some(out) = Arc::get_mut(&mut self.out) else {
            bail!("StatedriveConv: its output tensor is shared");
        };
        op.compute(&mut self.scratch, &input, out)?;
        Ok(tvec!(TValue::from_const(self.out.clone())))
    }

    fn reset_lanes(&mut self, _lanes: &[LaneId]) -> TractResult<()> {
        Ok(())
    }
}

impl TypedOp for ConvChainOp {
    fn output_facts(&self, _inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        Ok(tvec!(f32::fact(self.shape)))
    }

    as_op!();
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_the_op_lists() {
        assert_eq!(FastOps::parse("all"), Ok(FastOps::ALL));
        assert_eq!(FastOps::parse("none"), Ok(FastOps::NONE));
        assert_eq!(
            FastOps::parse("softmax"),
            Ok(FastOps {
                elu: false,
                softmax: true,
                conv: false,
            })
        );
        assert_eq!(FastOps::parse("elu, softmax,conv"), Ok(FastOps::ALL));
        assert!(
            FastOps::parse("gelu")
                .unwrap_err()
                .contains("elu, softmax, conv")
        );
        for list in ["all", "none", "elu", "conv", "elu,conv", "softmax,conv"] {
            let ops = FastOps::parse(list).unwrap();
            assert_eq!(FastOps::parse(&ops.name()), Ok(ops));
        }
    }

    /// A one-op model, [rows, len], under tract's op and ours: the same
    /// outputs on random inputs and odd lengths.
    #[test]
    fn row_softmax_matches_tracts_softmax() {
        for (rows, len) in [(1usize, 1usize), (3, 7), (5, 73), (2, 8), (4, 129)] {
            let mut model = TypedModel::default();
            let x = model.add_source("x", f32::fact([rows, len])).unwrap();
            let y = model
                .wire_node(
                    "sm",
                    Softmax::new(tvec![1], None, SoftmaxKind::Softmax),
                    &[x],
                )
                .unwrap();
            model.select_output_outlets(&y).unwrap();
            let data: Vec<f32> = (0..rows * len)
                .map(|i| ((i * 48271 % 1009) as f32 / 1009.0 - 0.5) * 20.0)
                .collect();
            let input = Tensor::from_shape(&[rows, len], &data).unwrap();
            let stock = model.clone().into_runnable().unwrap();
            let want = stock.run(tvec![input.clone().into_tvalue()]).unwrap();
            let mut ours = model;
            assert_eq!(FastOps::ALL.rewrite(&mut ours).unwrap(), 1);
            let ours = ours.into_runnable().unwrap();
            let got = ours.run(tvec![input.into_tvalue()]).unwrap();
            let want = want[0].try_as_plain_ram().unwrap();
            let want = want.as_slice::<f32>().unwrap();
            let got = got[0].try_as_plain_ram().unwrap();
            let got = got.as_slice::<f32>().unwrap();
            for (g, w) in got.iter().zip(want) {
                assert!((g - w).abs() <= 1e-6, "[{rows}, {len}]: {g} vs {w}");
            }
        }
    }

    /// A model of convolutions (`(c_out, k, stride, padding)` each, ELU
    /// after each) on `[1, c, h, w]`, weights from a fixed sequence.
    fn conv_model(
        c: usize,
        h: usize,
        w: usize,
        layers: &[(usize, usize, usize, usize)],
    ) -> TypedModel {
        let mut model = TypedModel::default();
        let mut x = model.add_source("x", f32::fact([1, c, h, w])).unwrap();
        let mut c_in = c;
        let mut seed = 1u32;
        let mut next = move || {
            seed = seed.wrapping_mul(1_103_515_245).wrapping_add(12345);
            ((seed >> 8) % 1000) as f32 / 1000.0 - 0.5
        };
        for (i, &(c_out, k, stride, pad)) in layers.iter().enumerate() {
            let weight: Vec<f32> = (0..c_out * c_in * k * k).map(|_| next() * 0.5).collect();
            let bias: Vec<f32> = (0..c_out).map(|_| next() * 0.2).collect();
            let kernel = model
                .add_const(
                    format!("k{i}"),
                    Tensor::from_shape(&[c_out, c_in, k, k], &weight).unwrap(),
                )
                .unwrap();
            let bias = model
                .add_const(
                    format!("b{i}"),
                    Tensor::from_shape(&[c_out], &bias).unwrap(),
                )
                .unwrap();
            let padding = if pad == 0 {
                PaddingSpec::Valid
            } else {
                PaddingSpec::Explicit(tvec![pad, pad], tvec![pad, pad])
            };
            let pool = tract_onnx::tract_core::ops::cnn::PoolSpec {
                data_format: DataFormat::NCHW,
                kernel_shape: tvec![k, k],
                padding,
                dilations: None,
                strides: Some(tvec![stride, stride]),
                input_channels: c_in,
                output_channels: c_out,
            };
            let conv = Conv::new(pool, KernelFormat::OIHW, 1, None);
            x = model
                .wire_node(format!("conv{i}"), conv, &[x, kernel, bias])
                .unwrap()[0];
            let elu = ElementWiseOp(
                Box::new(FusedElu {
                    alpha_bits: 1.0f32.to_bits(),
                    isa: Isa::detect(),
                }),
                None,
            );
            x = model.wire_node(format!("elu{i}"), elu, &[x]).unwrap()[0];
            c_in = c_out;
        }
        model.select_output_outlets(&[x]).unwrap();
        model.into_decluttered().unwrap()
    }

    /// How many convolutions were swapped, the output of a session's third
    /// run, and whether its three outputs lay at one address.
    fn run_model(mut model: TypedModel, ops: FastOps, input: &Tensor) -> (usize, Vec<f32>, bool) {
        let swapped = ops.rewrite_decluttered(&mut model).unwrap();
        model.optimize().unwrap();
        let plan = model.into_runnable().unwrap();
        let mut state = TypedSimpleState::new(&plan).unwrap();
        let mut at = vec![];
        let mut out = vec![];
        for _ in 0..3 {
            let o = state.run(tvec![input.clone().into_tvalue()]).unwrap();
            at.push(o[0].as_arc_tensor().map(|a| Arc::as_ptr(a) as usize));
            out = o[0]
                .try_as_plain_ram()
                .unwrap()
                .as_slice::<f32>()
                .unwrap()
                .to_vec();
        }
        (swapped, out, at.windows(2).all(|w| w[0] == w[1]))
    }

    /// The backbone's shapes and odd ones, under tract's convolution and
    /// ours: the same outputs; a padded convolution keeps tract's.
    #[test]
    fn conv_chain_matches_tracts_conv() {
        type Case = (
            usize,
            usize,
            usize,
            &'static [(usize, usize, usize, usize)],
            usize,
        );
        let cases: [Case; 5] = [
            (
                3,
                88,
                200,
                &[
                    (24, 5, 2, 0),
                    (36, 5, 2, 0),
                    (48, 5, 2, 0),
                    (64, 3, 1, 0),
                    (64, 3, 1, 0),
                ],
                5,
            ),
            (5, 13, 17, &[(7, 3, 2, 0), (19, 2, 1, 0)], 2),
            (2, 9, 9, &[(3, 2, 3, 0)], 1),
            // tract's declutter turns a 1 × 1 convolution into a matrix product first.
            (2, 9, 9, &[(3, 1, 1, 0)], 0),
            // The padded second layer stays tract's; the first is ours.
            (4, 12, 12, &[(9, 3, 1, 0), (6, 3, 1, 1)], 1),
        ];
        for (c, h, w, layers, expect) in cases {
            let model = conv_model(c, h, w, layers);
            let data: Vec<f32> = (0..c * h * w)
                .map(|i| ((i * 7919 % 1013) as f32 / 1013.0 - 0.5) * 2.0)
                .collect();
            let input = Tensor::from_shape(&[1, c, h, w], &data).unwrap();
            let (none, want, _) = run_model(model.clone(), FastOps::NONE, &input);
            let (swapped, got, same_tensor) = run_model(model, FastOps::ALL, &input);
            assert_eq!((none, swapped), (0, expect), "{layers:?}");
            // Where our op gives the model's output, every frame refills one
            // tensor: nothing allocated per frame.
            if swapped == layers.len() {
                assert!(same_tensor, "{layers:?}: a new output tensor each run");
            }
            assert_eq!(got.len(), want.len());
            // Two f32 summation orders over up to 600 terms a layer and five
            // layers (values near 3 here): a few ulp a layer apart. Each is
            // held to the f64 definition in `conv`'s own tests.
            for (g, w) in got.iter().zip(&want) {
                assert!(
                    (g - w).abs() <= 1e-4 * (1.0 + w.abs()),
                    "{layers:?}: {g} vs {w}"
                );
            }
        }
    }

    #[test]
    fn a_softmax_over_another_axis_keeps_tracts_op() {
        let mut model = TypedModel::default();
        let x = model.add_source("x", f32::fact([4, 6])).unwrap();
        let y = model
            .wire_node(
                "sm",
                Softmax::new(tvec![0], None, SoftmaxKind::Softmax),
                &[x],
            )
            .unwrap();
        model.select_output_outlets(&y).unwrap();
        assert_eq!(FastOps::ALL.rewrite(&mut model).unwrap(), 0);
        assert_eq!(FastOps::NONE.rewrite(&mut model).unwrap(), 0);
    }
}
