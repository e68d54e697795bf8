//! Tensors of the Open Inference Protocol in and out: a request's one input tensor as f64
//! rows (FP64, or FP32 converted; raw little-endian bytes or typed contents), the outputs a
//! request asks for, its parameters, and output tensors in the form the request used.
//!
//! Every refusal is INVALID_ARGUMENT under a field that names the tensor, such as
//! `inputs[q].shape`, with the reason.

use crate::error::Error;
use crate::proto::inference::{
    InferParameter, InferTensorContents, ModelInferRequest, infer_parameter::ParameterChoice,
    model_infer_response::InferOutputTensor,
};
use std::collections::HashMap;

/// The datatype of every output, and of inputs as they are computed with.
pub const FP64: &str = "FP64";
/// Accepted for inputs and widened to f64 exactly.
pub const FP32: &str = "FP32";

/// A request's input tensor, decoded: `rows` × `cols` values, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct InputRows {
    pub rows: usize,
    pub cols: usize,
    pub data: Vec<f64>,
    /// The request sent its data as `raw_input_contents`; the reply answers in kind.
    pub raw: bool,
}

/// The one input tensor of `req`, which must be called `name`, be FP64 or FP32, have the shape
/// `[N, width]` with N ≥ 1, and hold N·width finite values.
pub fn read_input(req: &ModelInferRequest, name: &str, width: usize) -> Result<InputRows, Error> {
    let tensor = match req.inputs.as_slice() {
        [] => {
            return Err(Error::invalid(
                "inputs",
                format!("give the input tensor '{name}' (FP64, shape [N, {width}])"),
            ));
        }
        [one] => one,
        many => {
            let names: Vec<&str> = many.iter().map(|t| t.name.as_str()).collect();
            return Err(Error::invalid(
                "inputs",
                format!(
                    "{} input tensors ({}), but the model has one, '{name}'",
                    many.len(),
                    names.join(", ")
                ),
            ));
        }
    };
    if tensor.name != name {
        return Err(Error::invalid(
            format!("inputs[{}].name", tensor.name),
            format!(
                "unknown input '{}'; the model's input is '{name}'",
                tensor.name
            ),
        ));
    }
    let field = |what: &str| format!("inputs[{name}].{what}");
    let element_bytes = match tensor.datatype.as_str() {
        FP64 => 8,
        FP32 => 4,
        other => {
            return Err(Error::invalid(
                field("datatype"),
                format!("'{other}' is not accepted; send FP64 (or FP32, widened to FP64)"),
            ));
        }
    };
    let (rows, cols) = match tensor.shape.as_slice() {
        [n, d] if *n >= 0 && *d >= 0 => (*n as u64, *d as u64),
        shape => {
            return Err(Error::invalid(
                field("shape"),
                format!("{shape:?} is not [N, {width}]: the input is N rows of {width} columns"),
            ));
        }
    };
    if cols != width as u64 {
        return Err(Error::invalid(
            field("shape"),
            format!("[{rows}, {cols}] has {cols} columns, but the model takes {width}"),
        ));
    }
    if rows == 0 {
        return Err(Error::invalid(
            field("shape"),
            "[0, _] holds no rows; give at least one",
        ));
    }
    // The decoded message bounds the data, but the shape is the client's: check its product.
    let elements = rows
        .checked_mul(cols)
        .filter(|&e| e <= (usize::MAX / 8) as u64)
        .ok_or_else(|| Error::invalid(field("shape"), format!("[{rows}, {cols}] is too large")))?
        as usize;
    let contents_used = tensor.contents.as_ref().is_some_and(holds_values);
    let raw = !req.raw_input_contents.is_empty();
    let data = if raw {
        if req.raw_input_contents.len() != req.inputs.len() {
            return Err(Error::invalid(
                "raw_input_contents",
                format!(
                    "{} entries for {} input tensors; give one per input, in order",
                    req.raw_input_contents.len(),
                    req.inputs.len()
                ),
            ));
        }
        if contents_used {
            return Err(Error::invalid(
                field("contents"),
                "set, but the request also has raw_input_contents; use one form",
            ));
        }
        let bytes = &req.raw_input_contents[0];
        let expected = elements as u64 * element_bytes as u64;
        if bytes.len() as u64 != expected {
            return Err(Error::invalid(
                field("raw_input_contents"),
                format!(
                    "{} bytes, but shape [{rows}, {cols}] of {} needs {expected}",
                    bytes.len(),
                    tensor.datatype
                ),
            ));
        }
        if element_bytes == 8 {
            bytes
                .chunks_exact(8)
                .map(|b| f64::from_le_bytes(b.try_into().expect("8 bytes")))
                .collect()
        } else {
            bytes
                .chunks_exact(4)
                .map(|b| f64::from(f32::from_le_bytes(b.try_into().expect("4 bytes"))))
                .collect()
        }
    } else {
        let contents = tensor.contents.as_ref().ok_or_else(|| {
            Error::invalid(
                field("contents"),
                "no data: send it in contents or raw_input_contents",
            )
        })?;
        let (values, typed_field): (Vec<f64>, &str) = if element_bytes == 8 {
            (contents.fp64_contents.clone(), "fp64_contents")
        } else {
            (
                contents
                    .fp32_contents
                    .iter()
                    .map(|&v| f64::from(v))
                    .collect(),
                "fp32_contents",
            )
        };
        if let Some(other) = other_contents(contents, typed_field) {
            return Err(Error::invalid(
                field("contents"),
                format!(
                    "holds {other}, but a {} tensor's values go in {typed_field}",
                    tensor.datatype
                ),
            ));
        }
        if values.len() != elements {
            return Err(Error::invalid(
                field("contents"),
                format!(
                    "{typed_field} holds {} values, but shape [{rows}, {cols}] needs {elements}",
                    values.len()
                ),
            ));
        }
        values
    };
    if let Some(i) = data.iter().position(|v| !v.is_finite()) {
        return Err(Error::invalid(
            field("data"),
            format!(
                "row {}, column {} is {}; every value must be finite",
                i / width.max(1),
                i % width.max(1),
                data[i]
            ),
        ));
    }
    Ok(InputRows {
        rows: rows as usize,
        cols: width,
        data,
        raw,
    })
}

fn holds_values(c: &InferTensorContents) -> bool {
    !(c.bool_contents.is_empty()
        && c.int_contents.is_empty()
        && c.int64_contents.is_empty()
        && c.uint_contents.is_empty()
        && c.uint64_contents.is_empty()
        && c.fp32_contents.is_empty()
        && c.fp64_contents.is_empty()
        && c.bytes_contents.is_empty())
}

/// The first typed field other than `allowed` that holds values.
fn other_contents(c: &InferTensorContents, allowed: &str) -> Option<&'static str> {
    [
        ("bool_contents", c.bool_contents.is_empty()),
        ("int_contents", c.int_contents.is_empty()),
        ("int64_contents", c.int64_contents.is_empty()),
        ("uint_contents", c.uint_contents.is_empty()),
        ("uint64_contents", c.uint64_contents.is_empty()),
        ("fp32_contents", c.fp32_contents.is_empty()),
        ("fp64_contents", c.fp64_contents.is_empty()),
        ("bytes_contents", c.bytes_contents.is_empty()),
    ]
    .into_iter()
    .find(|(name, empty)| *name != allowed && !empty)
    .map(|(name, _)| name)
}

/// Which of `available` the request asks for, in the order it asks (all of them, in the
/// model's order, when it names none). Unknown and repeated names are refused.
pub fn requested_outputs(
    req: &ModelInferRequest,
    available: &[&'static str],
) -> Result<Vec<&'static str>, Error> {
    if req.outputs.is_empty() {
        return Ok(available.to_vec());
    }
    let mut wanted: Vec<&'static str> = Vec::with_capacity(req.outputs.len());
    for out in &req.outputs {
        let found = available.iter().find(|a| **a == out.name).ok_or_else(|| {
            Error::invalid(
                format!("outputs[{}]", out.name),
                format!(
                    "unknown output '{}'; the model's outputs are {}",
                    out.name,
                    available.join(", ")
                ),
            )
        })?;
        if wanted.contains(found) {
            return Err(Error::invalid(
                format!("outputs[{}]", out.name),
                "asked for twice",
            ));
        }
        wanted.push(found);
    }
    Ok(wanted)
}

/// A boolean request parameter: absent is `false`; any other type is refused.
pub fn bool_parameter(
    parameters: &HashMap<String, InferParameter>,
    name: &str,
) -> Result<bool, Error> {
    match parameters
        .get(name)
        .and_then(|p| p.parameter_choice.as_ref())
    {
        None => Ok(false),
        Some(ParameterChoice::BoolParam(b)) => Ok(*b),
        Some(other) => Err(Error::invalid(
            format!("parameters[{name}]"),
            format!("must be a bool_param, got {other:?}"),
        )),
    }
}

/// A string parameter.
pub fn string_parameter(value: impl Into<String>) -> InferParameter {
    InferParameter {
        parameter_choice: Some(ParameterChoice::StringParam(value.into())),
    }
}

/// The reply's output tensors and, when `raw`, their raw contents.
#[derive(Debug, Default)]
pub struct Outputs {
    raw: bool,
    pub tensors: Vec<InferOutputTensor>,
    pub raw_contents: Vec<Vec<u8>>,
}

impl Outputs {
    /// Outputs answered as raw little-endian bytes (`raw`) or as typed `fp64_contents`.
    pub fn new(raw: bool) -> Self {
        Outputs {
            raw,
            ..Default::default()
        }
    }

    /// Adds an FP64 output of `shape` holding `values` (row-major), with its column names.
    pub fn push(&mut self, name: &str, shape: &[usize], values: &[f64], columns: &[String]) {
        debug_assert_eq!(shape.iter().product::<usize>(), values.len());
        let mut parameters = HashMap::new();
        if !columns.is_empty() {
            parameters.insert("columns".to_owned(), string_parameter(columns.join(",")));
        }
        let contents = if self.raw {
            let mut bytes = Vec::with_capacity(values.len() * 8);
            for v in values {
                bytes.extend_from_slice(&v.to_le_bytes());
            }
            self.raw_contents.push(bytes);
            None
        } else {
            Some(InferTensorContents {
                fp64_contents: values.to_vec(),
                ..Default::default()
            })
        };
        self.tensors.push(InferOutputTensor {
            name: name.to_owned(),
            datatype: FP64.to_owned(),
            shape: shape.iter().map(|&d| d as i64).collect(),
            parameters,
            contents,
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::proto::inference::model_infer_request::{
        InferInputTensor, InferRequestedOutputTensor,
    };

    fn typed(
        name: &str,
        datatype: &str,
        shape: &[i64],
        c: InferTensorContents,
    ) -> ModelInferRequest {
        ModelInferRequest {
            inputs: vec![InferInputTensor {
                name: name.into(),
                datatype: datatype.into(),
                shape: shape.to_vec(),
                parameters: HashMap::new(),
                contents: Some(c),
            }],
            ..Default::default()
        }
    }

    fn raw(name: &str, datatype: &str, shape: &[i64], bytes: Vec<u8>) -> ModelInferRequest {
        ModelInferRequest {
            inputs: vec![InferInputTensor {
                name: name.into(),
                datatype: datatype.into(),
                shape: shape.to_vec(),
                parameters: HashMap::new(),
                contents: None,
            }],
            raw_input_contents: vec![bytes],
            ..Default::default()
        }
    }

    fn fp64(values: &[f64]) -> InferTensorContents {
        InferTensorContents {
            fp64_contents: values.to_vec(),
            ..Default::default()
        }
    }

    fn field_of(e: Error) -> (String, String) {
        match e {
            Error::InvalidArgument { field, reason } => (field, reason),
            other => panic!("expected INVALID_ARGUMENT, got {other:?}"),
        }
    }

    #[test]
    fn raw_and_typed_fp64_and_fp32_decode_to_the_same_rows() {
        let values = [1.5, -2.25, 3.0e-7, 4.0, 5.0, -6.5];
        let typed64 = read_input(&typed("q", FP64, &[3, 2], fp64(&values)), "q", 2).unwrap();
        assert_eq!((typed64.rows, typed64.cols, typed64.raw), (3, 2, false));
        assert_eq!(typed64.data, values);
        let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        let raw64 = read_input(&raw("q", FP64, &[3, 2], bytes), "q", 2).unwrap();
        assert_eq!((raw64.data.as_slice(), raw64.raw), (&values[..], true));
        // FP32 is widened exactly: f32 values come back as the same numbers.
        let v32: Vec<f32> = values.iter().map(|&v| v as f32).collect();
        let widened: Vec<f64> = v32.iter().map(|&v| f64::from(v)).collect();
        let c32 = InferTensorContents {
            fp32_contents: v32.clone(),
            ..Default::default()
        };
        assert_eq!(
            read_input(&typed("q", FP32, &[3, 2], c32), "q", 2)
                .unwrap()
                .data,
            widened
        );
        let b32: Vec<u8> = v32.iter().flat_map(|v| v.to_le_bytes()).collect();
        assert_eq!(
            read_input(&raw("q", FP32, &[3, 2], b32), "q", 2)
                .unwrap()
                .data,
            widened
        );
    }

    #[test]
    fn every_bad_tensor_is_refused_under_a_field_naming_it() {
        let ok = fp64(&[1.0, 2.0]);
        let cases: Vec<(ModelInferRequest, &str, &str)> = vec![
            (
                ModelInferRequest::default(),
                "inputs",
                "give the input tensor 'q'",
            ),
            (
                typed("x", FP64, &[1, 2], ok.clone()),
                "inputs[x].name",
                "unknown input 'x'",
            ),
            (
                typed("q", "INT32", &[1, 2], ok.clone()),
                "inputs[q].datatype",
                "'INT32'",
            ),
            (
                typed("q", FP64, &[2], ok.clone()),
                "inputs[q].shape",
                "is not [N, 2]",
            ),
            (
                typed("q", FP64, &[1, 1, 2], ok.clone()),
                "inputs[q].shape",
                "is not [N, 2]",
            ),
            (
                typed("q", FP64, &[-1, 2], ok.clone()),
                "inputs[q].shape",
                "is not [N, 2]",
            ),
            (
                typed("q", FP64, &[1, 3], ok.clone()),
                "inputs[q].shape",
                "takes 2",
            ),
            (
                typed("q", FP64, &[0, 2], fp64(&[])),
                "inputs[q].shape",
                "no rows",
            ),
            (
                typed("q", FP64, &[i64::MAX, 2], ok.clone()),
                "inputs[q].shape",
                "too large",
            ),
            (
                typed("q", FP64, &[2, 2], ok.clone()),
                "inputs[q].contents",
                "needs 4",
            ),
            (
                typed(
                    "q",
                    FP64,
                    &[1, 2],
                    InferTensorContents {
                        int_contents: vec![1, 2],
                        ..Default::default()
                    },
                ),
                "inputs[q].contents",
                "holds int_contents",
            ),
            (
                typed("q", FP32, &[1, 2], ok.clone()),
                "inputs[q].contents",
                "holds fp64_contents",
            ),
            (
                raw("q", FP64, &[1, 2], vec![0; 15]),
                "inputs[q].raw_input_contents",
                "needs 16",
            ),
            (
                raw("q", FP32, &[1, 2], vec![0; 16]),
                "inputs[q].raw_input_contents",
                "needs 8",
            ),
            (
                typed("q", FP64, &[1, 2], fp64(&[1.0, f64::NAN])),
                "inputs[q].data",
                "row 0, column 1 is NaN",
            ),
            (
                raw(
                    "q",
                    FP64,
                    &[1, 2],
                    [f64::INFINITY, 0.0]
                        .iter()
                        .flat_map(|v| v.to_le_bytes())
                        .collect(),
                ),
                "inputs[q].data",
                "inf",
            ),
        ];
        for (req, field, reason) in cases {
            let (f, r) = field_of(read_input(&req, "q", 2).unwrap_err());
            assert_eq!(f, field, "{r}");
            assert!(r.contains(reason), "{field}: {r}");
        }
        // Both forms at once, and a raw list that does not match the inputs.
        let mut both = raw("q", FP64, &[1, 2], vec![0; 16]);
        both.inputs[0].contents = Some(ok.clone());
        assert_eq!(
            field_of(read_input(&both, "q", 2).unwrap_err()).0,
            "inputs[q].contents"
        );
        let mut extra = raw("q", FP64, &[1, 2], vec![0; 16]);
        extra.raw_input_contents.push(vec![0; 16]);
        assert_eq!(
            field_of(read_input(&extra, "q", 2).unwrap_err()).0,
            "raw_input_contents"
        );
        let mut two = typed("q", FP64, &[1, 2], ok.clone());
        two.inputs.push(two.inputs[0].clone());
        assert!(
            field_of(read_input(&two, "q", 2).unwrap_err())
                .1
                .contains("2 input tensors")
        );
    }

    #[test]
    fn outputs_are_all_by_default_and_named_ones_in_the_order_asked() {
        let all = ["mean", "variance", "jacobian"];
        let mut req = ModelInferRequest::default();
        assert_eq!(requested_outputs(&req, &all).unwrap(), all);
        let ask = |name: &str| InferRequestedOutputTensor {
            name: name.into(),
            parameters: HashMap::new(),
        };
        req.outputs = vec![ask("jacobian"), ask("mean")];
        assert_eq!(requested_outputs(&req, &all).unwrap(), ["jacobian", "mean"]);
        req.outputs = vec![ask("mean"), ask("mean")];
        assert!(
            field_of(requested_outputs(&req, &all).unwrap_err())
                .1
                .contains("twice")
        );
        req.outputs = vec![ask("torque")];
        let (f, r) = field_of(requested_outputs(&req, &all).unwrap_err());
        assert_eq!(f, "outputs[torque]");
        assert!(r.contains("mean, variance, jacobian"), "{r}");
    }

    #[test]
    fn outputs_answer_raw_bytes_or_typed_values_and_parameters_are_typed() {
        let mut raw_out = Outputs::new(true);
        raw_out.push("mean", &[1, 2], &[0.5, -1.0], &["x".into(), "y".into()]);
        assert_eq!(raw_out.raw_contents[0].len(), 16);
        assert_eq!(
            f64::from_le_bytes(raw_out.raw_contents[0][8..].try_into().unwrap()),
            -1.0
        );
        assert!(raw_out.tensors[0].contents.is_none());
        assert_eq!(raw_out.tensors[0].shape, vec![1, 2]);
        let mut typed_out = Outputs::new(false);
        typed_out.push("mean", &[1, 2], &[0.5, -1.0], &[]);
        assert!(typed_out.raw_contents.is_empty());
        assert_eq!(
            typed_out.tensors[0]
                .contents
                .as_ref()
                .unwrap()
                .fp64_contents,
            vec![0.5, -1.0]
        );
        let mut p = HashMap::new();
        assert!(!bool_parameter(&p, "inverse").unwrap());
        p.insert(
            "inverse".to_owned(),
            InferParameter {
                parameter_choice: Some(ParameterChoice::BoolParam(true)),
            },
        );
        assert!(bool_parameter(&p, "inverse").unwrap());
        p.insert("inverse".to_owned(), string_parameter("yes"));
        assert_eq!(
            field_of(bool_parameter(&p, "inverse").unwrap_err()).0,
            "parameters[inverse]"
        );
    }
}
