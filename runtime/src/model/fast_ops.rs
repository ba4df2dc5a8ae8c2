//! statedrive's own implementations of the ops tract runs slowly on this
//! model, plugged into tract without forking it: the maths of
//! [`crate::model::kernels`] behind tract's op traits.
//!
//! Two ops, each switchable for side-by-side measurement ([`FastOps`]):
//!
//! - **ELU**: registered for the ONNX `Elu` node through
//!   `Onnx::op_register`, as one in-place element-wise op, where tract
//!   expands it into `LT`, `Exp`, `Sub` and `Iff` over a boolean tensor;
//! - **Softmax**: after tract has optimised a part, each of its softmax
//!   nodes over the last axis of an f32 tensor (the attention rows) is
//!   swapped for [`RowSoftmax`], a fused single-row kernel. Swapping after
//!   optimisation, not at load, leaves tract's axis rewrites (which move the
//!   softmax between `[3, 73, 73]` and `[1, 3, 73, 73]`) as they were; a
//!   softmax over another axis keeps tract's op.
//!
//! Start-up only (building the framework, rewriting a model). The ops' eval
//! runs on the tick: in place on the tensor tract hands over, no
//! allocation, no clock, no I/O, no panic (errors are `TractResult`s).

use tract_hir::internal::{ElementWiseIntoHir, InferenceOp};
use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::element_wise::{ElementWiseMiniOp, ElementWiseOp};
use tract_onnx::tract_core::ops::nn::{Softmax, SoftmaxKind};

use crate::model::kernels::{self, Isa};

/// Which of statedrive's ops a plan uses; the default is all of them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FastOps {
    /// ELU as one fused element-wise op.
    pub elu: bool,
    /// Softmax over the last axis as one fused row kernel.
    pub softmax: bool,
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
    };
    /// tract's own ops only (what the plan was before these existed).
    pub const NONE: FastOps = FastOps {
        elu: false,
        softmax: false,
    };

    /// Parse a comma-separated list: `all`, `none`, or any of `elu`,
    /// `softmax`.
    pub fn parse(s: &str) -> Result<FastOps, String> {
        let mut ops = FastOps::NONE;
        for word in s.split(',').map(str::trim).filter(|w| !w.is_empty()) {
            match word {
                "all" => ops = FastOps::ALL,
                "none" => {}
                "elu" => ops.elu = true,
                "softmax" => ops.softmax = true,
                other => {
                    return Err(format!(
                        "unknown op {other:?}: the ops are elu, softmax (or all, none)"
                    ));
                }
            }
        }
        Ok(ops)
    }

    /// The list [`FastOps::parse`] reads back.
    pub fn name(self) -> &'static str {
        match (self.elu, self.softmax) {
            (true, true) => "all",
            (true, false) => "elu",
            (false, true) => "softmax",
            (false, false) => "none",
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
                softmax: true
            })
        );
        assert_eq!(FastOps::parse("elu, softmax"), Ok(FastOps::ALL));
        assert!(FastOps::parse("gelu").unwrap_err().contains("elu, softmax"));
        for ops in [FastOps::ALL, FastOps::NONE, FastOps::parse("elu").unwrap()] {
            assert_eq!(FastOps::parse(ops.name()), Ok(ops));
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
