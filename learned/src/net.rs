//! The explorer's network: a small fully convolutional stack (GG-CNN class) of 3 × 3 dilated
//! convolutions, and its export to ONNX.
//!
//! Every layer pads to keep the image size ("same"), so the network maps an image of any size
//! to per-pixel maps of the same size; a pixel's output depends on the
//! [`Fcn::receptive_field_px`]-wide square around it. Training (`grasp-train`) computes
//! exactly this function on patches of that size; inference runs it through ort, exported
//! unpadded over the image's interior ([`Fcn::to_onnx_interior`]), where it is the same.

use prost::Message;

use crate::input::{BORDER_PX, CHANNELS};

// The rendered border covers half the receptive field (see `input::BORDER_PX`).
const _: () = assert!(Fcn::RECEPTIVE_FIELD_PX / 2 <= BORDER_PX as usize);
use crate::model::{ModelError, ModelInfo, OUTPUTS};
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
        Self::standard_with(Self::HIDDEN)
    }

    /// The standard architecture with `hidden` channels in its 3 × 3 layers (inference time
    /// grows with its square).
    #[must_use]
    pub fn standard_with(hidden: usize) -> Self {
        let mut layers = Vec::new();
        let mut in_channels = CHANNELS;
        for &dilation in &Self::DILATIONS {
            layers.push(ConvLayer::zeros(in_channels, hidden, 3, dilation, true));
            in_channels = hidden;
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
    /// output `maps` `[1, OUTPUTS, H, W]`, `info` in the metadata. `H` and `W` are symbolic:
    /// the model file runs on an image of any size.
    #[must_use]
    pub fn to_onnx(&self, info: &ModelInfo) -> Vec<u8> {
        self.onnx_with(info, None)
    }

    /// The same network on an image fixed at `rows × cols`, which tract plans for that size
    /// (about three times faster to run than the symbolic graph), with unpadded convolutions:
    /// its output is the image's interior, `rows` and `cols` less the receptive field's width
    /// less one, where every pixel's receptive field lies inside the image. There each output
    /// is exactly [`Fcn::to_onnx`]'s, with no work spent on the pixels nearer the edge.
    /// `rows` and `cols` must be at least the receptive field.
    #[must_use]
    pub fn to_onnx_interior(&self, info: &ModelInfo, rows: usize, cols: usize) -> Vec<u8> {
        self.onnx_with(info, Some((rows, cols)))
    }

    /// The ONNX graph: symbolic in size with padded ("same") convolutions, or with `interior`
    /// the image fixed at `(rows, cols)` and no padding.
    fn onnx_with(&self, info: &ModelInfo, interior: Option<(usize, usize)>) -> Vec<u8> {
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
            let pad = if interior.is_some() { 0 } else { layer.pad() };
            let (k_, d, p) = (layer.kernel as i64, layer.dilation as i64, pad as i64);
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
                input: vec![image_value(crate::model::INPUT_NAME, CHANNELS, interior)],
                output: vec![image_value(
                    crate::model::OUTPUT_NAME,
                    OUTPUTS,
                    interior.map(|(r, c)| {
                        let lost = self.receptive_field_px() - 1;
                        (r - lost, c - lost)
                    }),
                )],
            }),
            metadata_props: info.to_metadata(),
        };
        model.encode_to_vec()
    }
}

impl Fcn {
    /// The network an ONNX model of [`Fcn::to_onnx`]'s form holds: a chain of `Conv` nodes,
    /// each optionally followed by a `Relu`, with their weights as float initializers, each
    /// convolution square, unit-stride, ungrouped and padded to keep the image size. This is
    /// how a shipped model is read back to be fine-tuned, and what inference re-exports at a
    /// fixed size; any other graph is refused, so the network read back computes exactly
    /// what the file's graph does.
    pub fn from_onnx(bytes: &[u8]) -> Result<Self, ModelError> {
        let bad = |why: String| ModelError::NotOnnx(format!("not an explorer network: {why}"));
        let model =
            onnx::ModelProto::decode(bytes).map_err(|e| ModelError::NotOnnx(e.to_string()))?;
        let graph = model.graph.ok_or_else(|| bad("no graph".into()))?;
        let tensor = |name: &str, len: usize| -> Result<Vec<f32>, ModelError> {
            let t = graph
                .initializer
                .iter()
                .find(|t| t.name == name)
                .ok_or_else(|| bad(format!("no initializer {name}")))?;
            if t.data_type != onnx::FLOAT || t.raw_data.len() != 4 * len {
                return Err(bad(format!("initializer {name} is not {len} raw floats")));
            }
            Ok(t.raw_data
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect())
        };
        let mut layers: Vec<ConvLayer> = Vec::new();
        let mut input = crate::model::INPUT_NAME.to_owned();
        let mut in_channels = CHANNELS;
        for node in &graph.node {
            if node.input.first() != Some(&input) || node.output.len() != 1 {
                return Err(bad(format!(
                    "node {} is not the next link of the chain",
                    node.name
                )));
            }
            match node.op_type.as_str() {
                "Relu" => {
                    let last = layers
                        .last_mut()
                        .filter(|l| !l.relu)
                        .ok_or_else(|| bad(format!("{} follows no convolution", node.name)))?;
                    last.relu = true;
                }
                "Conv" => {
                    let ints = |key: &str| {
                        node.attribute
                            .iter()
                            .find(|a| a.name == key)
                            .map_or(&[][..], |a| a.ints.as_slice())
                    };
                    let (kernel, dilation) = match (ints("kernel_shape"), ints("dilations")) {
                        ([k, k2], [d, d2])
                            if k == k2
                                && d == d2
                                && k % 2 == 1
                                && (1..=15).contains(k)
                                && (1..=64).contains(d) =>
                        {
                            (*k as usize, *d as usize)
                        }
                        _ => return Err(bad(format!("{} is not a square odd kernel", node.name))),
                    };
                    keeps_the_image_size(node, kernel, dilation).map_err(bad)?;
                    let [_, w, b] = node.input.as_slice() else {
                        return Err(bad(format!("{} has no weight and bias", node.name)));
                    };
                    let bias_len = graph
                        .initializer
                        .iter()
                        .find(|t| &t.name == b)
                        .map_or(0, |t| t.raw_data.len() / 4);
                    if bias_len == 0 || bias_len > 1024 {
                        return Err(bad(format!("{} has no usable bias", node.name)));
                    }
                    // The tensors are read, sizes checked, before anything is allocated for
                    // them: a crafted header cannot ask for more than the file holds.
                    let layer = ConvLayer {
                        in_channels,
                        out_channels: bias_len,
                        kernel,
                        dilation,
                        relu: false,
                        weights: tensor(w, bias_len * in_channels * kernel * kernel)?,
                        bias: tensor(b, bias_len)?,
                    };
                    in_channels = bias_len;
                    layers.push(layer);
                }
                other => return Err(bad(format!("unexpected {other} node"))),
            }
            input.clone_from(&node.output[0]);
        }
        if layers.is_empty() || in_channels != OUTPUTS || input != crate::model::OUTPUT_NAME {
            return Err(bad(format!(
                "the chain does not end in {OUTPUTS} output maps"
            )));
        }
        Ok(Self { layers })
    }
}

/// Checks that `Conv` node `node` of a square `kernel` at `dilation` is unit-stride,
/// ungrouped and padded to keep the image size, and has no attribute besides those; the
/// error says which attribute differs.
fn keeps_the_image_size(
    node: &onnx::NodeProto,
    kernel: usize,
    dilation: usize,
) -> Result<(), String> {
    // ONNX pads nothing unless told: a kernel wider than one tap must say it keeps the size.
    let same = (dilation * (kernel - 1) / 2) as i64;
    let mut padded = same == 0;
    for a in &node.attribute {
        let fits = match a.name.as_str() {
            "kernel_shape" | "dilations" => true,
            "pads" => {
                padded = a.ints == [same; 4];
                padded
            }
            "strides" => a.ints == [1, 1],
            "group" => a.i == 1,
            _ => false,
        };
        if !fits {
            return Err(format!(
                "{} has an attribute {} this reader does not take (only unit-stride, \
                 ungrouped convolutions padded to keep the image size)",
                node.name, a.name
            ));
        }
    }
    if !padded {
        return Err(format!(
            "{} does not pad {same} pixels on each side to keep the image size",
            node.name
        ));
    }
    Ok(())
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

/// An image tensor's declaration, `[1, channels, H, W]`: its size fixed at `(H, W)`, or
/// symbolic.
fn image_value(name: &str, channels: usize, size: Option<(usize, usize)>) -> onnx::ValueInfoProto {
    onnx::ValueInfoProto {
        name: name.into(),
        r#type: Some(onnx::TypeProto {
            tensor_type: Some(onnx::TensorTypeProto {
                elem_type: onnx::FLOAT,
                shape: Some(onnx::TensorShapeProto {
                    dim: vec![
                        fixed(1),
                        fixed(channels as i64),
                        size.map_or_else(|| symbol("height"), |(r, _)| fixed(r as i64)),
                        size.map_or_else(|| symbol("width"), |(_, c)| fixed(c as i64)),
                    ],
                }),
            }),
        }),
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

#[cfg(test)]
mod tests {
    use super::*;

    fn info() -> ModelInfo {
        ModelInfo {
            gripper: "default".into(),
            pixel_m: 0.0027,
            height_scale_m: 0.05,
            trained_on: "test".into(),
        }
    }

    #[test]
    fn a_network_reads_back_from_its_onnx_exactly() {
        let mut net = Fcn::standard();
        for (l, layer) in net.layers.iter_mut().enumerate() {
            for (i, w) in layer.weights.iter_mut().enumerate() {
                *w = ((i * 7 + l * 13) % 23) as f32 / 23.0 - 0.5;
            }
            for (i, b) in layer.bias.iter_mut().enumerate() {
                *b = i as f32 * 0.01 - 0.05;
            }
        }
        let back = Fcn::from_onnx(&net.to_onnx(&info())).unwrap();
        assert_eq!(back, net);
    }

    #[test]
    fn the_shipped_model_reads_back_and_other_graphs_are_refused() {
        let shipped = include_bytes!("../../models/default.onnx");
        let net = Fcn::from_onnx(shipped).unwrap();
        assert_eq!(net.parameters(), 4420);
        assert_eq!(net.receptive_field_px(), Fcn::RECEPTIVE_FIELD_PX);

        assert!(matches!(
            Fcn::from_onnx(b"not a model"),
            Err(ModelError::NotOnnx(_))
        ));
        // A graph whose last layer does not give the output maps.
        let mut short = Fcn::standard();
        short.layers.pop();
        let err = Fcn::from_onnx(&short.to_onnx(&info())).unwrap_err();
        assert!(err.to_string().contains("output maps"), "{err}");
        // A weight tensor of the wrong size.
        let mut model = onnx::ModelProto::decode(&Fcn::standard().to_onnx(&info())[..]).unwrap();
        if let Some(g) = model.graph.as_mut() {
            g.initializer[0].raw_data.truncate(8);
        }
        let err = Fcn::from_onnx(&model.encode_to_vec()).unwrap_err();
        assert!(err.to_string().contains("conv0.weight"), "{err}");
        // Convolutions that do not keep the image size: a stride, and no padding.
        let changed = |edit: &dyn Fn(&mut Vec<onnx::AttributeProto>)| {
            let mut model =
                onnx::ModelProto::decode(&Fcn::standard().to_onnx(&info())[..]).unwrap();
            if let Some(g) = model.graph.as_mut() {
                edit(&mut g.node[2].attribute);
            }
            Fcn::from_onnx(&model.encode_to_vec())
                .unwrap_err()
                .to_string()
        };
        let err = changed(&|attributes| {
            for a in attributes.iter_mut().filter(|a| a.name == "strides") {
                a.ints = vec![2, 2];
            }
        });
        assert!(err.contains("strides"), "{err}");
        let err = changed(&|a| a.retain(|a| a.name != "pads"));
        assert!(err.contains("does not pad 2 pixels"), "{err}");
    }

    #[test]
    fn an_interior_export_fixes_the_image_and_drops_the_padding() {
        let net = Fcn::from_onnx(include_bytes!("../../models/default.onnx")).unwrap();
        let exported = net.to_onnx_interior(&info(), 83, 175);
        let model = onnx::ModelProto::decode(&exported[..]).unwrap();
        let graph = model.graph.unwrap();
        let convs: Vec<_> = graph.node.iter().filter(|n| n.op_type == "Conv").collect();
        assert_eq!(convs.len(), net.layers.len());
        for node in convs {
            let pads = node.attribute.iter().find(|a| a.name == "pads").unwrap();
            assert_eq!(pads.ints, [0, 0, 0, 0], "{}", node.name);
        }
        // The file's graph is refused as a chain: it no longer keeps the image size.
        assert!(Fcn::from_onnx(&exported).is_err());
        let lost = Fcn::RECEPTIVE_FIELD_PX - 1;
        for (value, size) in [
            (&graph.input[0], (83, 175)),
            (&graph.output[0], (83 - lost, 175 - lost)),
        ] {
            let dims: Vec<_> = value
                .r#type
                .as_ref()
                .unwrap()
                .tensor_type
                .as_ref()
                .unwrap()
                .shape
                .as_ref()
                .unwrap()
                .dim
                .iter()
                .map(|d| d.dim_value)
                .collect();
            assert_eq!(dims[2..], [Some(size.0 as i64), Some(size.1 as i64)]);
        }
    }
}
