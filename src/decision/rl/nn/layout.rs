//! Where each layer's weights and biases sit in the caller's flat parameter vector.

use serde::{Deserialize, Serialize};

use super::{Activation, Input, Mlp, OneHotRows};

/// Where one layer's weights and biases are in the flat parameter vector. Rows are padded to a
/// multiple of 8 (`stride`) with weights that stay zero, so every loop runs whole 8-lane chunks: a
/// 2-wide output layer would otherwise fall to masked loads and stores, slow on some CPUs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub(super) struct Layer {
    pub(super) inputs: usize,
    pub(super) outputs: usize,
    pub(super) stride: usize,
    /// Offset of the `inputs × stride` weights (input-major), followed by the `stride` biases.
    pub(super) offset: usize,
}

impl Layer {
    pub(super) fn weights(&self) -> std::ops::Range<usize> {
        self.offset..self.offset + self.inputs * self.stride
    }

    #[cfg(test)]
    pub(super) fn row(&self, j: usize) -> std::ops::Range<usize> {
        let start = self.offset + j * self.stride;
        start..start + self.stride
    }

    pub(super) fn biases(&self) -> std::ops::Range<usize> {
        let start = self.offset + self.inputs * self.stride;
        start..start + self.stride
    }

    pub(super) fn len(&self) -> usize {
        (self.inputs + 1) * self.stride
    }
}

impl Mlp {
    /// The layout of a one-hot network starting at `start` in a flat vector.
    pub fn new(n_obs: usize, hidden: &[usize], n_out: usize, activation: Activation, start: usize) -> Mlp {
        Mlp::with_input(Input::OneHot, n_obs, hidden, n_out, activation, start)
    }

    /// The layout of a network fed as `input` (whose own `n_obs`, for [`Input::Index`], wins).
    pub fn with_input(
        input: Input,
        n_obs: usize,
        hidden: &[usize],
        n_out: usize,
        activation: Activation,
        start: usize,
    ) -> Mlp {
        let pad = |w: usize| w.div_ceil(8) * 8;
        let first = match input {
            Input::OneHot => n_obs,
            Input::Index { .. } => 1,
        };
        let mut widths = vec![first];
        widths.extend_from_slice(hidden);
        widths.push(n_out);
        let mut offset = start;
        let layers = widths
            .windows(2)
            .enumerate()
            .map(|(l, w)| {
                // A layer's inputs are the previous layer's padded outputs (the one-hot input is not).
                let inputs = if l == 0 { w[0] } else { pad(w[0]) };
                let layer = Layer { inputs, outputs: w[1], stride: pad(w[1]), offset };
                offset += layer.len();
                layer
            })
            .collect();
        Mlp { layers, activation, input, start, len: offset - start }
    }

    /// How the observation is fed.
    pub fn input(&self) -> Input {
        self.input
    }

    /// Its shape in words: "one-hot over 9 points, 9 → 64 → 64 → 2 (relu)".
    pub fn describe(&self) -> String {
        let input = match self.input {
            Input::OneHot => format!("one-hot over {} points", self.observations()),
            Input::Index { n_obs, first, divisor: 1.0 } => {
                format!("index (k + {first}) over {n_obs} points")
            }
            Input::Index { n_obs, first, divisor } => format!("index ((k + {first}) / {divisor}) over {n_obs} points"),
        };
        let mut widths = vec![self.inputs().to_string()];
        widths.extend(self.layers.iter().map(|l| l.outputs.to_string()));
        format!("{input}, {} ({:?})", widths.join(" → "), self.activation).to_lowercase()
    }

    /// Number of observations it takes (`0 ≤ o < observations()`).
    pub fn observations(&self) -> usize {
        match self.input {
            Input::OneHot => self.inputs(),
            Input::Index { n_obs, .. } => n_obs,
        }
    }

    /// Number of parameters.
    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Number of inputs: the observations for a one-hot network, 1 for an index one.
    pub fn inputs(&self) -> usize {
        self.layers.first().map_or(0, |l| l.inputs)
    }

    /// Where the network's parameters end in the flat vector.
    pub fn end(&self) -> usize {
        self.start + self.len
    }

    pub fn n_out(&self) -> usize {
        self.layers.last().map_or(0, |l| l.outputs)
    }

    /// Where the first layer's rows are: a backward pass gives a gradient only to the rows of the
    /// observations it goes through.
    pub fn one_hot_rows(&self) -> OneHotRows {
        let first = self.layers.first().copied().unwrap_or(Layer { inputs: 0, outputs: 0, stride: 0, offset: 0 });
        let n_obs = if self.input.is_one_hot() { first.inputs } else { 0 };
        OneHotRows { offset: first.offset, stride: first.stride, n_obs }
    }
}

impl OneHotRows {
    /// The weights of observation `o`.
    pub fn row(&self, o: usize) -> std::ops::Range<usize> {
        let start = self.offset + o * self.stride;
        start..start + self.stride
    }

    /// Appends to `out`, in increasing order and merged where adjacent, the rows of the
    /// observations not in `sorted` (increasing, no repeats).
    pub fn others(&self, sorted: &[usize], out: &mut Vec<std::ops::Range<usize>>) {
        let mut at = self.offset;
        for &o in sorted.iter().filter(|&&o| o < self.n_obs) {
            if self.row(o).start > at {
                out.push(at..self.row(o).start);
            }
            at = self.row(o).end;
        }
        if self.row(self.n_obs).start > at {
            out.push(at..self.row(self.n_obs).start);
        }
    }
}

impl Input {
    pub fn is_one_hot(&self) -> bool {
        matches!(self, Input::OneHot)
    }
}
