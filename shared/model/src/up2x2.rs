//! The 2x2 stride-2 transposed convolution (no bias) as one training op with its own
//! backward, on the Flex CPU backend.
//!
//! [`crate::gemm::up2x2`] writes it with burn ops: a product to `[4 O, H W]`, then a
//! reshape, a permute and a reshape that interleave the four taps; its backward copies the
//! transposes back through burn's autodiff. Here the product and the interleave are one op:
//! tap row `(o, dy, dx)` of the product fills output cells `(2 i + dy, 2 j + dx)`; the
//! backward gathers those cells back into `[4 O, H W]`, and the weight and input gradients
//! are one product each. The values are the transposed convolution's up to float rounding
//! (a test compares them and both gradients with burn's `ConvTranspose2d`).

use burn::backend::autodiff::Autodiff;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::{Backend, Dispatch, Flex, backend_extension};
use burn::tensor::{DType, Tensor};

use crate::conv3x3::{View, WeightOp, autodiff_forward, flex_forward, gemm, release, scratch};

/// The shapes: `x [b, c, h, w]`, burn's weight `[c, o, 2, 2]`, output `[b, o, 2h, 2w]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct UpDims {
    /// Batch.
    pub b: usize,
    /// Input channels.
    pub c: usize,
    /// Output channels.
    pub o: usize,
    /// Input height.
    pub h: usize,
    /// Input width.
    pub w: usize,
}

impl UpDims {
    fn hw(self) -> usize {
        self.h * self.w
    }

    /// Rows of the taps' product: `(o, dy, dx)`.
    fn rows(self) -> usize {
        4 * self.o
    }
}

/// `x [b, c, h, w]` up-convolved by `weight [c, o, 2, 2]` (kernel 2, stride 2): one op with
/// its own backward. Falls back to [`crate::gemm::up2x2`] when not f32 or empty.
pub fn up2x2(x: Tensor<4>, weight: Tensor<4>) -> Tensor<4> {
    let [b, c, h, w] = x.dims();
    let [wc, o, kh, kw] = weight.dims();
    let dims = UpDims { b, c, o, h, w };
    if x.dtype() != DType::F32
        || weight.dtype() != DType::F32
        || (wc, kh, kw) != (c, 2, 2)
        || b * c * o * h * w == 0
    {
        return crate::gemm::up2x2(x, weight);
    }
    Tensor::from_dispatch(<Dispatch as Up2x2Backend>::occ_up2x2(
        x.into_dispatch(),
        weight.into_dispatch(),
        dims,
    ))
}

/// The op, routed by burn's dispatch to Flex or to Flex under autodiff.
#[backend_extension(Flex, Autodiff)]
pub trait Up2x2Backend: Backend {
    /// `x [b, c, h, w]`, `weight [c, o, 2, 2]`: the transposed convolution, `[b, o, 2h, 2w]`.
    fn occ_up2x2(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        dims: UpDims,
    ) -> FloatTensor<Self>;
}

/// The op as a [`WeightOp`].
#[derive(Debug)]
struct Up2x2;

impl WeightOp for Up2x2 {
    type Dims = UpDims;

    fn shapes(d: UpDims) -> [[usize; 4]; 3] {
        [
            [d.b, d.c, d.h, d.w],
            [d.c, d.o, 2, 2],
            [d.b, d.o, 2 * d.h, 2 * d.w],
        ]
    }

    /// The forward: `y [b, o, 2h, 2w]`.
    fn forward(x: &[f32], weight: &[f32], d: UpDims) -> Vec<f32> {
        let (hw, rows) = (d.hw(), d.rows());
        let mut y = vec![0.0f32; d.b * d.o * 4 * hw];
        let mut z = scratch(rows * hw);
        for bi in 0..d.b {
            // z[(o, dy, dx), t] = sum_c w[c, (o, dy, dx)] x[c, t]: the weight `[c, 4 o]` read
            // transposed.
            gemm(
                rows,
                hw,
                d.c,
                &mut z,
                (0, hw, 1),
                false,
                View::new(weight, 0, 1, rows),
                View::new(x, bi * d.c * hw, hw, 1),
            );
            let out = &mut y[bi * d.o * 4 * hw..(bi + 1) * d.o * 4 * hw];
            for (r, tap) in z.chunks_exact(hw).enumerate() {
                let (o, dy, dx) = (r / 4, (r / 2) % 2, r % 2);
                for i in 0..d.h {
                    let row = &mut out[(o * 2 * d.h + 2 * i + dy) * 2 * d.w..][..2 * d.w];
                    for (j, &v) in tap[i * d.w..(i + 1) * d.w].iter().enumerate() {
                        row[2 * j + dx] = v;
                    }
                }
            }
        }
        release(z);
        y
    }

    /// The backward of the forward for `grad [b, o, 2h, 2w]`: the input gradient (only when
    /// `need_dx`) and the weight gradient `[c, o, 2, 2]`.
    fn backward(
        x: &[f32],
        weight: &[f32],
        grad: &[f32],
        d: UpDims,
        need_dx: bool,
    ) -> (Option<Vec<f32>>, Vec<f32>) {
        let (hw, rows) = (d.hw(), d.rows());
        let mut dw = vec![0.0f32; d.c * rows];
        let mut dx = need_dx.then(|| vec![0.0f32; d.b * d.c * hw]);
        let mut dz = scratch(rows * hw);
        for bi in 0..d.b {
            let g = &grad[bi * d.o * 4 * hw..(bi + 1) * d.o * 4 * hw];
            for (r, tap) in dz.chunks_exact_mut(hw).enumerate() {
                let (o, dy, dx) = (r / 4, (r / 2) % 2, r % 2);
                for i in 0..d.h {
                    let row = &g[(o * 2 * d.h + 2 * i + dy) * 2 * d.w..][..2 * d.w];
                    for (j, v) in tap[i * d.w..(i + 1) * d.w].iter_mut().enumerate() {
                        *v = row[2 * j + dx];
                    }
                }
            }
            // dW[c, r] = sum_t x[c, t] dz[r, t].
            gemm(
                d.c,
                rows,
                hw,
                &mut dw,
                (0, rows, 1),
                bi > 0,
                View::new(x, bi * d.c * hw, hw, 1),
                View::new(&dz, 0, 1, hw),
            );
            if let Some(dx) = dx.as_mut() {
                // dx[c, t] = sum_r w[c, r] dz[r, t].
                gemm(
                    d.c,
                    hw,
                    rows,
                    &mut dx[bi * d.c * hw..(bi + 1) * d.c * hw],
                    (0, hw, 1),
                    false,
                    View::new(weight, 0, rows, 1),
                    View::new(&dz, 0, hw, 1),
                );
            }
        }
        release(dz);
        (dx, dw)
    }
}

impl Up2x2Backend for Flex {
    fn occ_up2x2(x: FlexTensor, weight: FlexTensor, dims: UpDims) -> FlexTensor {
        flex_forward::<Up2x2>(&x, &weight, dims)
    }
}

impl<C: CheckpointStrategy> Up2x2Backend for Autodiff<Flex, C> {
    fn occ_up2x2(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        dims: UpDims,
    ) -> FloatTensor<Self> {
        autodiff_forward::<Up2x2, C>(x, weight, dims)
    }
}
