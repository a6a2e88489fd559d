//! Initial weights: PyTorch's `nn.Linear` default and Stable-Baselines3's orthogonal
//! initialisation. The order of the random draws is part of every seeded run's results.

use rand::RngExt;

use super::{Init, Mlp};

impl Mlp {
    /// Fills this network's part of `params` (the padding with zeros).
    pub fn init(&self, params: &mut [f32], init: Init, rng: &mut impl rand::Rng) {
        let last = self.layers.len() - 1;
        for (l, layer) in self.layers.iter().enumerate() {
            params[layer.offset..layer.offset + layer.len()].fill(0.0);
            // Real inputs: the previous layer's real width (the rest are padding rows).
            let real_inputs = if l == 0 { layer.inputs } else { self.layers[l - 1].outputs };
            let at = |j: usize, k: usize| layer.offset + j * layer.stride + k;
            match init {
                Init::PyTorchDefault => {
                    let bound = 1.0 / (real_inputs as f64).sqrt();
                    for j in 0..real_inputs {
                        for k in 0..layer.outputs {
                            params[at(j, k)] = rng.random_range(-bound..bound) as f32;
                        }
                    }
                    for k in 0..layer.outputs {
                        params[layer.biases().start + k] = rng.random_range(-bound..bound) as f32;
                    }
                }
                Init::Orthogonal { hidden_gain, output_gain } => {
                    let gain = if l == last { output_gain } else { hidden_gain };
                    // PyTorch's weight is outputs × inputs; ours is its transpose. Either way one
                    // side is orthonormal, scaled by the gain. Biases stay zero.
                    let q = orthonormal(real_inputs, layer.outputs, rng);
                    for j in 0..real_inputs {
                        for k in 0..layer.outputs {
                            params[at(j, k)] = (gain * q[j * layer.outputs + k]) as f32;
                        }
                    }
                }
            }
        }
    }
}

/// A standard normal sample (Box–Muller), f64.
fn normal(rng: &mut impl rand::Rng) -> f64 {
    let u1: f64 = 1.0 - rng.random::<f64>();
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// A random `rows × cols` matrix (row-major) with orthonormal columns if `rows ≥ cols`, orthonormal
/// rows otherwise: modified Gram–Schmidt on Gaussian vectors, as `torch.nn.init.orthogonal_`'s QR
/// with its sign correction.
pub fn orthonormal(rows: usize, cols: usize, rng: &mut impl rand::Rng) -> Vec<f64> {
    let (tall, short) = (rows.max(cols), rows.min(cols));
    // `short` vectors of length `tall`.
    let mut v: Vec<Vec<f64>> = (0..short).map(|_| (0..tall).map(|_| normal(rng)).collect()).collect();
    for i in 0..short {
        for j in 0..i {
            let (a, b) = v.split_at_mut(i);
            let proj: f64 = a[j].iter().zip(&b[0]).map(|(x, y)| x * y).sum();
            for (x, y) in b[0].iter_mut().zip(&a[j]) {
                *x -= proj * y;
            }
        }
        let norm = v[i].iter().map(|x| x * x).sum::<f64>().sqrt().max(1e-12);
        for x in &mut v[i] {
            *x /= norm;
        }
    }
    let mut m = vec![0.0; rows * cols];
    for r in 0..rows {
        for c in 0..cols {
            m[r * cols + c] = if rows >= cols { v[c][r] } else { v[r][c] };
        }
    }
    m
}
