//! The explorer's network: a small fully convolutional stack (GG-CNN class) of 3 × 3 dilated
//! convolutions, and its export to ONNX.
//!
//! Every layer pads to keep the image size ("same"), so the network maps an image of any size
//! to per-pixel maps of the same size; a pixel's output depends on the
//! [`Fcn::receptive_field_px`]-wide square around it. Training (`grasp-train`) computes
//! exactly this function on patches of that size; inference runs the exported graph through
//! ort.

use prost::Message;

use crate::input::{BORDER_PX, CHANNELS};

// The rendered border covers half the receptive field (see `input::BORDER_PX`).
const _: () = assert!(Fcn::RECEPTIVE_FIELD_PX / 2 <= BORDER_PX as usize);
use crate::model::{ModelInfo, OUTPUTS};
use crate::onnx;

/// One convolution: `out_channels` filters of `kernel × kernel` taps spaced `dilation` pixels
/// apart, plus a bias, then optionally a rectifier (`ReLU`).
#[derive(Debug, Clone, PartialEq)]
pub struct ConvLayer {
    /// Input channels.
    pub in_channels: usize,
    /// Output channels.
    pub out_channels: usize,
    /// Kernel edge, taps (odd).
    pub kernel: usize,
    /// Tap spacing, pixels.
    pub dilation: usize,
    /// Whether a rectifier (`ReLU`) follows.
    pub relu: bool,
    /// Weights, `[out][in][ky][kx]` row-major (ONNX's OIHW).
    pub weights: Vec<f32>,
    /// Biases, one per output channel.
    pub bias: Vec<f32>,
}

impl ConvLayer {
    /// Zero padding on each side that keeps the image size.
    #[must_use]
    pub fn pad(&self) -> usize {
        self.dilation * (self.kernel - 1) / 2
    }
}

/// The network: layers applied in order.
#[derive(Debug, Clone, PartialEq)]
pub struct Fcn {
    /// The layers.
    pub layers: Vec<ConvLayer>,
}

impl Fcn {
    /// Hidden channels of the standard architecture.
    pub const HIDDEN: usize = 12;
    /// Dilations of the standard architecture's 3 × 3 layers (a 31-pixel receptive field).
    pub const DILATIONS: [usize; 4] = [1, 2, 4, 8];
    /// The standard receptive field, pixels.
    pub const RECEPTIVE_FIELD_PX: usize = {
        let mut rf = 1;
        let mut k = 0;
        while k < Self::DILATIONS.len() {
            rf += 2 * Self::DILATIONS[k];
            k += 1;
        }
        rf
    };

    /// The standard architecture with zero weights: [`Fcn::DILATIONS`] 3 × 3 layers of
    /// [`Fcn::HIDDEN`] channels with rectifiers, then a 1 × 1 layer to the [`OUTPUTS`] maps.
    #[must_use]
    pub fn standard() -> Self {
        let mut layers = Vec::new();
        let mut in_channels = CHANNELS;
        for &dilation in &Self::DILATIONS {
            layers.push(ConvLayer::zeros(
                in_channels,
                Self::HIDDEN,
                3,
                dilation,
                true,
            ));
            in_channels = Self::HIDDEN;
        }
        layers.push(ConvLayer::zeros(in_channels, OUTPUTS, 1, 1, false));
        Self { layers }
    }

    /// The width of the square of input pixels one output pixel depends on.
    #[must_use]
    pub fn receptive_field_px(&self) -> usize {
        1 + self.layers.iter().map(|l| 2 * l.pad()).sum::<usize>()
    }

    /// Weights and biases in all.
    #[must_use]
    pub fn parameters(&self) -> usize {
        self.layers
            .iter()
            .map(|l| l.weights.len() + l.bias.len())
            .sum()
    }

    /// The network as an ONNX model (opset 13): input `height_map` `[1, CHANNELS, H, W]`,
    /// output `maps` `[1, OUTPUTS, H, W]`, `info` in the metadata.
    #[must_use]
    pub fn to_onnx(&self, info: &ModelInfo) -> Vec<u8> {
        let mut nodes = Vec::new();
        let mut initializers = Vec::new();
        let mut input = crate::model::INPUT_NAME.to_owned();
        let last = self.layers.len() - 1;
        for (k, layer) in self.layers.iter().enumerate() {
            let (w, b) = (format!("conv{k}.weight"), format!("conv{k}.bias"));
            initializers.push(tensor(
                &w,
                &[
                    layer.out_channels,
                    layer.in_channels,
                    layer.kernel,
                    layer.kernel,
                ],
                &layer.weights,
            ));
            initializers.push(tensor(&b, &[layer.out_channels], &layer.bias));
            let conv_out = if k == last && !layer.relu {
                crate::model::OUTPUT_NAME.to_owned()
            } else {
                format!("conv{k}")
            };
            let (k_, d, p) = (
                layer.kernel as i64,
                layer.dilation as i64,
                layer.pad() as i64,
            );
            nodes.push(onnx::NodeProto {
                input: vec![input.clone(), w, b],
                output: vec![conv_out.clone()],
                name: format!("conv{k}"),
                op_type: "Conv".into(),
                attribute: vec![
                    ints("kernel_shape", &[k_, k_]),
                    ints("dilations", &[d, d]),
                    ints("pads", &[p, p, p, p]),
                    ints("strides", &[1, 1]),
                    onnx::AttributeProto {
                        name: "group".into(),
                        i: 1,
                        ints: Vec::new(),
                        r#type: onnx::ATTRIBUTE_INT,
                    },
                ],
            });
            input = conv_out;
            if layer.relu {
                let out = if k == last {
                    crate::model::OUTPUT_NAME.to_owned()
                } else {
                    format!("relu{k}")
                };
                nodes.push(onnx::NodeProto {
                    input: vec![input.clone()],
                    output: vec![out.clone()],
                    name: format!("relu{k}"),
                    op_type: "Relu".into(),
                    attribute: Vec::new(),
                });
                input = out;
            }
        }
        let image = |name: &str, channels: usize| onnx::ValueInfoProto {
            name: name.into(),
            r#type: Some(onnx::TypeProto {
                tensor_type: Some(onnx::TensorTypeProto {
                    elem_type: onnx::FLOAT,
                    shape: Some(onnx::TensorShapeProto {
                        dim: vec![
                            fixed(1),
                            fixed(channels as i64),
                            symbol("height"),
                            symbol("width"),
                        ],
                    }),
                }),
            }),
        };
        let model = onnx::ModelProto {
            ir_version: 8,
            opset_import: vec![onnx::OperatorSetIdProto {
                domain: String::new(),
                version: 13,
            }],
            producer_name: "grasp-train".into(),
            producer_version: env!("CARGO_PKG_VERSION").into(),
            doc_string: "Learned ISF start proposals: per-pixel start quality (logit), \
                         cos 2φ, sin 2φ of the jaw and the width over the stroke."
                .into(),
            graph: Some(onnx::GraphProto {
                node: nodes,
                name: "explorer".into(),
                initializer: initializers,
                input: vec![image(crate::model::INPUT_NAME, CHANNELS)],
                output: vec![image(crate::model::OUTPUT_NAME, OUTPUTS)],
            }),
            metadata_props: info.to_metadata(),
        };
        model.encode_to_vec()
    }
}

impl ConvLayer {
    /// A layer of zero weights and biases.
    #[must_use]
    pub fn zeros(
        in_channels: usize,
        out_channels: usize,
        kernel: usize,
        dilation: usize,
        relu: bool,
    ) -> Self {
        Self {
            in_channels,
            out_channels,
            kernel,
            dilation,
            relu,
            weights: vec![0.0; out_channels * in_channels * kernel * kernel],
            bias: vec![0.0; out_channels],
        }
    }
}

fn tensor(name: &str, dims: &[usize], data: &[f32]) -> onnx::TensorProto {
    onnx::TensorProto {
        dims: dims.iter().map(|&d| d as i64).collect(),
        data_type: onnx::FLOAT,
        name: name.into(),
        raw_data: data.iter().flat_map(|v| v.to_le_bytes()).collect(),
    }
}

fn ints(name: &str, values: &[i64]) -> onnx::AttributeProto {
    onnx::AttributeProto {
        name: name.into(),
        i: 0,
        ints: values.to_vec(),
        r#type: onnx::ATTRIBUTE_INTS,
    }
}

fn fixed(v: i64) -> onnx::Dimension {
    onnx::Dimension {
        dim_value: Some(v),
        dim_param: None,
    }
}

fn symbol(name: &str) -> onnx::Dimension {
    onnx::Dimension {
        dim_value: None,
        dim_param: Some(name.into()),
    }
}
