//! The kernel-2, stride-2 3D convolution g_w, as a reshape, a permute and one matmul.
//!
//! candle 0.11 has no conv3d. With kernel 2 and stride 2 the receptive fields do not overlap, so
//! the convolution is exactly: cut the channels-last volume `[B, N, N, N, C]` into its 2³ blocks,
//! lay each block's 8·C values out as one row, and multiply by a `[8·C, C_out]` weight matrix.
//! Channels-last keeps each row's values close in memory, and the one matmul is as fast as candle
//! gets on a CPU.

use candle_core::{Result, Tensor};

/// Applies the kernel-2/stride-2 convolution with `weight` `[8·C, C_out]` (rows ordered by
/// `(dz, dy, dx, channel)`) and `bias` `[C_out]` to `x` `[B, N, N, N, C]` (z, y, x, channel).
/// `N` must be even.
pub fn conv2x2x2(x: &Tensor, weight: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    let (b, n, n_y, n_x, c) = x.dims5()?;
    if n != n_y || n != n_x || n % 2 != 0 {
        candle_core::bail!("conv2x2x2 needs an even cube, got {n}×{n_y}×{n_x}");
    }
    let h = n / 2;
    let blocks = x
        .reshape(vec![b, h, 2, h, 2, h, 2, c])?
        .permute(vec![0, 1, 3, 5, 2, 4, 6, 7])?
        .contiguous()?
        .reshape((b * h * h * h, 8 * c))?;
    let mut out = blocks.matmul(weight)?;
    if let Some(bias) = bias {
        out = out.broadcast_add(bias)?;
    }
    let c_out = weight.dim(1)?;
    out.reshape((b, h, h, h, c_out))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Var};

    /// The convolution written as loops, independently of the matmul formulation.
    fn naive(
        x: &[f32],
        b: usize,
        n: usize,
        c: usize,
        w: &[f32],
        bias: &[f32],
        c_out: usize,
    ) -> Vec<f32> {
        let h = n / 2;
        let mut out = vec![0.0f32; b * h * h * h * c_out];
        for bi in 0..b {
            for z in 0..h {
                for y in 0..h {
                    for xx in 0..h {
                        for o in 0..c_out {
                            let mut s = bias[o];
                            for dz in 0..2 {
                                for dy in 0..2 {
                                    for dx in 0..2 {
                                        for ci in 0..c {
                                            let xi = ((((bi * n + 2 * z + dz) * n + 2 * y + dy)
                                                * n)
                                                + 2 * xx
                                                + dx)
                                                * c
                                                + ci;
                                            let wi =
                                                (((dz * 2 + dy) * 2 + dx) * c + ci) * c_out + o;
                                            s += x[xi] * w[wi];
                                        }
                                    }
                                }
                            }
                            out[(((bi * h + z) * h + y) * h + xx) * c_out + o] = s;
                        }
                    }
                }
            }
        }
        out
    }

    #[test]
    fn matmul_convolution_equals_the_loop_convolution_in_values_and_gradients() -> Result<()> {
        let dev = Device::Cpu;
        let (b, n, c, c_out) = (2, 4, 3, 5);
        // Seeded inputs (candle's CPU generator cannot be seeded).
        let mut rng = voxel_grid::random::SplitMix64::new(6);
        let mut draw = |count: usize| -> Vec<f32> {
            (0..count)
                .map(|_| 2.0 * rng.next_f64() as f32 - 1.0)
                .collect()
        };
        let x = Tensor::from_vec(draw(b * n * n * n * c), (b, n, n, n, c), &dev)?;
        let w = Var::from_tensor(&Tensor::from_vec(
            draw(8 * c * c_out),
            (8 * c, c_out),
            &dev,
        )?)?;
        let bias = Tensor::from_vec(draw(c_out), c_out, &dev)?;
        let got = conv2x2x2(&x, w.as_tensor(), Some(&bias))?;
        assert_eq!(got.dims(), &[b, 2, 2, 2, c_out]);
        let xs = x.flatten_all()?.to_vec1::<f32>()?;
        let ws = w.as_tensor().flatten_all()?.to_vec1::<f32>()?;
        let expected = naive(&xs, b, n, c, &ws, &bias.to_vec1::<f32>()?, c_out);
        for (g, e) in got.flatten_all()?.to_vec1::<f32>()?.iter().zip(&expected) {
            assert!((g - e).abs() < 1e-4, "{g} vs {e}");
        }
        // d(sum of outputs)/dw[row, o] = sum over blocks of the input value that row reads.
        let grads = got.sum_all()?.backward()?;
        let gw = grads
            .get(w.as_tensor())
            .expect("a gradient")
            .flatten_all()?
            .to_vec1::<f32>()?;
        let h = n / 2;
        for dz in 0..2 {
            for dy in 0..2 {
                for dx in 0..2 {
                    for ci in 0..c {
                        let mut s = 0.0f32;
                        for bi in 0..b {
                            for z in 0..h {
                                for y in 0..h {
                                    for xx in 0..h {
                                        s += xs[((((bi * n + 2 * z + dz) * n + 2 * y + dy) * n)
                                            + 2 * xx
                                            + dx)
                                            * c
                                            + ci];
                                    }
                                }
                            }
                        }
                        let row = ((dz * 2 + dy) * 2 + dx) * c + ci;
                        for o in 0..c_out {
                            assert!(
                                (gw[row * c_out + o] - s).abs() < 1e-3,
                                "{} vs {s}",
                                gw[row * c_out + o]
                            );
                        }
                    }
                }
            }
        }
        Ok(())
    }

    #[test]
    fn odd_or_non_cubic_inputs_are_errors() -> Result<()> {
        let dev = Device::Cpu;
        let w = Tensor::zeros((8, 1), DType::F32, &dev)?;
        for shape in [(1, 3, 3, 3, 1), (1, 2, 4, 2, 1)] {
            let e = conv2x2x2(&Tensor::zeros(shape, DType::F32, &dev)?, &w, None).unwrap_err();
            assert!(e.to_string().contains("even cube"), "{e}");
        }
        Ok(())
    }
}
