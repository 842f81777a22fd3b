//! Training the explorer's network ([`Fcn`]) on patches: forward and backward passes of its
//! convolutions with no padding over a patch exactly one receptive field wide, so the single
//! output pixel is what the full-image network computes at the patch's centre.
//!
//! Activations are stored pixel-major (`[pixel][channel]`); a convolution is an im2col
//! followed by one matrix product (`matrixmultiply`), and its backward pass the two
//! transposed products and a col2im.

use grasp_learned::net::{ConvLayer, Fcn};

/// A layer's forward results kept for its backward pass.
struct Cache {
    /// The im2col matrix, `[out pixel][in channel · k · k]`.
    cols: Vec<f32>,
    /// Pre-activations, `[out pixel][out channel]`.
    z: Vec<f32>,
    /// Input edge, pixels.
    size_in: usize,
    /// Output edge, pixels.
    size_out: usize,
}

/// Gradients of every weight and bias, laid out like the network's.
#[derive(Debug, Clone, PartialEq)]
pub struct Gradients {
    /// Per layer: weight gradients then bias gradients.
    pub layers: Vec<(Vec<f32>, Vec<f32>)>,
}

impl Gradients {
    /// Zero gradients shaped like `net`.
    #[must_use]
    pub fn zeros(net: &Fcn) -> Self {
        Self {
            layers: net
                .layers
                .iter()
                .map(|l| (vec![0.0; l.weights.len()], vec![0.0; l.bias.len()]))
                .collect(),
        }
    }

    /// Adds `other` to these.
    pub fn add(&mut self, other: &Self) {
        for ((w, b), (ow, ob)) in self.layers.iter_mut().zip(&other.layers) {
            w.iter_mut().zip(ow).for_each(|(a, b)| *a += b);
            b.iter_mut().zip(ob).for_each(|(a, b)| *a += b);
        }
    }
}

fn im2col(layer: &ConvLayer, input: &[f32], size_in: usize) -> (Vec<f32>, usize) {
    let (k, d, c_in) = (layer.kernel, layer.dilation, layer.in_channels);
    let size_out = size_in - d * (k - 1);
    let j = c_in * k * k;
    let mut cols = vec![0.0f32; size_out * size_out * j];
    for y in 0..size_out {
        for x in 0..size_out {
            let row = &mut cols[(y * size_out + x) * j..][..j];
            for c in 0..c_in {
                for ky in 0..k {
                    for kx in 0..k {
                        let src = (y + ky * d) * size_in + x + kx * d;
                        row[(c * k + ky) * k + kx] = input[src * c_in + c];
                    }
                }
            }
        }
    }
    (cols, size_out)
}

/// `c[m×n] (+)= a[m×k] · b`, with `b` given by its strides (`rsb`, `csb`).
#[allow(unsafe_code, clippy::too_many_arguments)]
fn gemm(
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    (rsa, csa): (isize, isize),
    b: &[f32],
    (rsb, csb): (isize, isize),
    c: &mut [f32],
    accumulate: bool,
) {
    assert!(a.len() >= m * k && b.len() >= k * n && c.len() >= m * n);
    // SAFETY: the asserts above bound every index the strides reach: `a` is read at
    // `i·rsa + p·csa` for i < m, p < k, `b` at `p·rsb + j·csb` for p < k, j < n, and the
    // callers pass the strides of dense row- or column-major matrices of those shapes; `c` is
    // written row-major `m × n`.
    unsafe {
        matrixmultiply::sgemm(
            m,
            k,
            n,
            1.0,
            a.as_ptr(),
            rsa,
            csa,
            b.as_ptr(),
            rsb,
            csb,
            if accumulate { 1.0 } else { 0.0 },
            c.as_mut_ptr(),
            n as isize,
            1,
        );
    }
}

/// The network's output at the centre of `patch` (`[pixel][channel]`, one receptive field
/// wide), and what the backward pass needs.
fn forward(net: &Fcn, patch: &[f32], size: usize) -> (Vec<f32>, Vec<Cache>) {
    let mut caches = Vec::with_capacity(net.layers.len());
    let mut act = patch.to_vec();
    let mut size_in = size;
    for layer in &net.layers {
        let (cols, size_out) = im2col(layer, &act, size_in);
        let (pixels, j, c_out) = (
            size_out * size_out,
            layer.in_channels * layer.kernel * layer.kernel,
            layer.out_channels,
        );
        let mut z = vec![0.0f32; pixels * c_out];
        // z = cols · Wᵀ: W is [out][j] row-major, so Wᵀ has row stride 1, column stride j.
        gemm(
            pixels,
            j,
            c_out,
            &cols,
            (j as isize, 1),
            &layer.weights,
            (1, j as isize),
            &mut z,
            false,
        );
        for row in z.chunks_mut(c_out) {
            row.iter_mut().zip(&layer.bias).for_each(|(v, b)| *v += b);
        }
        act = if layer.relu {
            z.iter().map(|&v| v.max(0.0)).collect()
        } else {
            z.clone()
        };
        caches.push(Cache {
            cols,
            z,
            size_in,
            size_out,
        });
        size_in = size_out;
    }
    (act, caches)
}

/// The network's outputs at the centre of `patch`.
#[must_use]
pub fn predict(net: &Fcn, patch: &[f32], size: usize) -> Vec<f32> {
    forward(net, patch, size).0
}

/// Runs `patch` forward, asks `loss` for the loss and its gradient at the outputs, and returns
/// the loss and every parameter's gradient.
pub fn gradients(
    net: &Fcn,
    patch: &[f32],
    size: usize,
    loss: impl FnOnce(&[f32]) -> (f32, Vec<f32>),
) -> (f32, Gradients) {
    let (out, caches) = forward(net, patch, size);
    let (value, mut upstream) = loss(&out);
    let mut grads = Gradients::zeros(net);
    for (l, (layer, cache)) in net.layers.iter().zip(&caches).enumerate().rev() {
        let (k, d, c_in, c_out) = (
            layer.kernel,
            layer.dilation,
            layer.in_channels,
            layer.out_channels,
        );
        let (pixels, j) = (cache.size_out * cache.size_out, c_in * k * k);
        // Through the ReLU.
        if layer.relu {
            upstream
                .iter_mut()
                .zip(&cache.z)
                .for_each(|(g, &z)| *g = if z > 0.0 { *g } else { 0.0 });
        }
        let (dw, db) = &mut grads.layers[l];
        // dW[out×j] = dZᵀ · cols.
        gemm(
            c_out,
            pixels,
            j,
            &upstream,
            (1, c_out as isize),
            &cache.cols,
            (j as isize, 1),
            dw,
            false,
        );
        for row in upstream.chunks(c_out) {
            db.iter_mut().zip(row).for_each(|(b, g)| *b += g);
        }
        if l == 0 {
            break;
        }
        // dCols[pixels×j] = dZ · W, then col2im.
        let mut dcols = vec![0.0f32; pixels * j];
        gemm(
            pixels,
            c_out,
            j,
            &upstream,
            (c_out as isize, 1),
            &layer.weights,
            (j as isize, 1),
            &mut dcols,
            false,
        );
        let mut dinput = vec![0.0f32; cache.size_in * cache.size_in * c_in];
        for y in 0..cache.size_out {
            for x in 0..cache.size_out {
                let row = &dcols[(y * cache.size_out + x) * j..][..j];
                for c in 0..c_in {
                    for ky in 0..k {
                        for kx in 0..k {
                            let dst = (y + ky * d) * cache.size_in + x + kx * d;
                            dinput[dst * c_in + c] += row[(c * k + ky) * k + kx];
                        }
                    }
                }
            }
        }
        upstream = dinput;
    }
    (value, grads)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn random_net(rng: &mut rand_chacha::ChaCha8Rng) -> Fcn {
        let mut net = Fcn {
            layers: vec![
                ConvLayer::zeros(2, 3, 3, 1, true),
                ConvLayer::zeros(3, 3, 3, 2, true),
                ConvLayer::zeros(3, 2, 1, 1, false),
            ],
        };
        for l in &mut net.layers {
            l.weights
                .iter_mut()
                .for_each(|w| *w = rng.random_range(-0.5..0.5));
            l.bias
                .iter_mut()
                .for_each(|b| *b = rng.random_range(0.0..0.3));
        }
        net
    }

    /// Loss ½‖out − target‖².
    fn squared(target: Vec<f32>) -> impl Fn(&[f32]) -> (f32, Vec<f32>) {
        move |out: &[f32]| {
            let g: Vec<f32> = out.iter().zip(&target).map(|(o, t)| o - t).collect();
            (0.5 * g.iter().map(|v| v * v).sum::<f32>(), g)
        }
    }

    #[test]
    fn backward_matches_finite_differences() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let net = random_net(&mut rng);
        let size = net.receptive_field_px();
        assert_eq!(size, 7);
        let patch: Vec<f32> = (0..size * size * 2)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        let loss = squared(vec![0.3, -0.2]);
        let (_, grads) = gradients(&net, &patch, size, &loss);
        let eps = 1e-3f32;
        let mut checked = 0;
        for l in 0..net.layers.len() {
            for i in 0..net.layers[l].weights.len() {
                let mut plus = net.clone();
                plus.layers[l].weights[i] += eps;
                let mut minus = net.clone();
                minus.layers[l].weights[i] -= eps;
                let numeric = (loss(&predict(&plus, &patch, size)).0
                    - loss(&predict(&minus, &patch, size)).0)
                    / (2.0 * eps);
                let analytic = grads.layers[l].0[i];
                assert!(
                    (numeric - analytic).abs() < 2e-3 * (1.0 + numeric.abs()),
                    "layer {l} weight {i}: numeric {numeric}, analytic {analytic}"
                );
                checked += 1;
            }
            for i in 0..net.layers[l].bias.len() {
                let mut plus = net.clone();
                plus.layers[l].bias[i] += eps;
                let mut minus = net.clone();
                minus.layers[l].bias[i] -= eps;
                let numeric = (loss(&predict(&plus, &patch, size)).0
                    - loss(&predict(&minus, &patch, size)).0)
                    / (2.0 * eps);
                assert!((numeric - grads.layers[l].1[i]).abs() < 2e-3 * (1.0 + numeric.abs()));
            }
        }
        assert_eq!(checked, 2 * 3 * 9 + 3 * 3 * 9 + 3 * 2);
        // Some gradient is non-zero: the check above cannot pass on an all-zero pair alone.
        assert!(
            grads
                .layers
                .iter()
                .any(|(w, _)| w.iter().any(|v| v.abs() > 1e-4))
        );
    }
}
