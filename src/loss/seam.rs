//! The seam term (issue 17): `seam_weight · mean_k ‖f(a_k) − f(b_k)‖²` over a step's seam
//! pairs ([`crate::scene::seam`]), f the field's stored-value RGB at each side. It pulls the
//! two sides of every cut towards each other, whichever moved, so that a style step cannot
//! open a line along a tile or chart border; its gradient joins the view's dL/dcolour in the
//! same field step.

use std::sync::Arc;

use crate::error::{Error, Result};
use crate::gpu::kernels::{self, seam_l2};
use crate::gpu::{Buffer, BufferDesc, Context, Pipeline};
use crate::vgg::ops::elementwise;

/// The seam term's value and its gradient per side, in the order of the colours given.
pub struct SeamValue {
    /// `seam_weight · mean_k ‖f(a_k) − f(b_k)‖²` over the n pairs.
    pub loss: f32,
    /// d(loss)/d(colour) of each of the 2n colours given, in their order.
    pub grad: Vec<[f32; 3]>,
}

/// The seam term's kernel (`seam_l2.comp`) and its weight.
pub struct SeamLoss {
    pipeline: Pipeline,
    /// `seam_weight`: the term's multiplier (0 switches its pull off).
    pub weight: f32,
}

impl SeamLoss {
    /// Builds the kernel on `ctx` for a term weighed by `weight`.
    pub fn new(ctx: &Arc<Context>, weight: f32) -> Result<Self> {
        Ok(SeamLoss {
            pipeline: Pipeline::compute(ctx, &kernels::SEAM_L2, &[])?,
            weight,
        })
    }

    /// The term at `rgb`: the field's colours at n pairs' first sides, then at their second
    /// sides (2n in all).
    pub fn eval(&self, ctx: &Arc<Context>, rgb: &[[f32; 3]]) -> Result<SeamValue> {
        if rgb.is_empty() || !rgb.len().is_multiple_of(2) {
            return Err(Error::InvalidInput(format!(
                "seam term of {} colours: give both sides of each pair",
                rgb.len()
            )));
        }
        let n = rgb.len() / 2;
        let src = ctx.buffer_from("seam rgb", rgb)?;
        let grad = Buffer::new(ctx, "seam grad", BufferDesc::storage(rgb.len() as u64 * 12))?;
        let sq = Buffer::new(ctx, "seam squares", BufferDesc::storage(n as u64 * 4))?;
        let push = seam_l2::Push {
            n: n as u32,
            scale: 2.0 * self.weight / n as f32,
        };
        let bindings = seam_l2::Bindings {
            rgb: src.bind(),
            grad: grad.bind(),
            sq: sq.bind(),
        };
        ctx.submit(|rec| elementwise(rec, &self.pipeline, &bindings, &push, n))?;
        let sq: Vec<f32> = ctx.readback(&sq, 0, n)?;
        let sum: f64 = sq.iter().map(|&s| s as f64).sum();
        Ok(SeamValue {
            loss: (self.weight as f64 * sum / n as f64) as f32,
            grad: ctx.readback(&grad, 0, rgb.len())?,
        })
    }
}
