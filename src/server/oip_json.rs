//! The JSON part of an OIP REST inference body, read in one pass with each input's `data`
//! going straight into a compact list of its values: a parsed JSON tree costs about 20 times
//! the text of a number array (a boxed value per element), these lists 1 to 4 bytes per
//! element, less than the text itself. Everything else in the body stays a JSON tree, so the
//! checks that read it are unchanged.

use std::fmt;

use serde::de::{self, DeserializeSeed, Deserializer, MapAccess, SeqAccess, Visitor};
use serde::Deserialize;
use serde_json::{Map, Value};

use super::error::ApiError;
use super::oip::Data;

/// A body: `inputs` as [`Inputs`], every other key as JSON.
pub struct InferBody {
    /// The body without `inputs`: `id`, `parameters`, `outputs`, ...
    pub header: Value,
    pub inputs: Inputs,
}

/// The `inputs` of a body as given.
pub enum Inputs {
    Absent,
    /// A value that is not a list.
    NotAList,
    List(Vec<InputJson>),
}

/// One element of `inputs`: its keys other than `data` as JSON (`None` when the element is not
/// an object), and its data.
pub struct InputJson {
    pub fields: Option<Map<String, Value>>,
    pub data: Option<JsonData>,
}

/// The leaves of a (nested) JSON array in order, kept in the most compact form every leaf so
/// far fits, with the first leaf each OIP datatype cannot take.
#[derive(Debug, Default, PartialEq)]
pub struct JsonData {
    count: usize,
    /// While every leaf is an integer in 0..=255.
    small: Option<Vec<u8>>,
    /// While every leaf is a number and some is not a small integer (the `f64 as f32` of each).
    numbers: Option<Vec<f32>>,
    /// While every leaf is a string.
    strings: Option<Vec<Vec<u8>>>,
    not_uint8: Option<usize>,
    not_fp32: Option<usize>,
    not_bytes: Option<usize>,
}

/// A leaf as JSON gives it.
enum Leaf<'a> {
    Small(u8),
    /// Any other number: `as_f64` of serde_json's number.
    Number(f64),
    String(&'a str),
    /// `null`, a bool or an object.
    Other,
}

impl JsonData {
    fn new() -> Self {
        Self {
            small: Some(Vec::new()),
            numbers: None,
            strings: Some(Vec::new()),
            ..Default::default()
        }
    }

    fn push(&mut self, leaf: Leaf) {
        let i = self.count;
        self.count += 1;
        let number = match leaf {
            Leaf::Small(v) => Some((Some(v), f64::from(v))),
            Leaf::Number(v) => Some((None, v)),
            Leaf::String(_) | Leaf::Other => None,
        };
        match number {
            Some((small, value)) => {
                if let (Some(v), Some(list)) = (small, self.small.as_mut()) {
                    list.push(v);
                } else {
                    if let Some(list) = self.small.take() {
                        // The first leaf that is not a small integer: the list so far widens.
                        self.not_uint8.get_or_insert(i);
                        self.numbers = Some(list.iter().map(|&v| f32::from(v)).collect());
                    }
                    self.not_uint8.get_or_insert(i);
                    if let Some(list) = self.numbers.as_mut() {
                        list.push(value as f32);
                    }
                }
            }
            None => {
                self.not_uint8.get_or_insert(i);
                self.not_fp32.get_or_insert(i);
                self.small = None;
                self.numbers = None;
            }
        }
        match (leaf_str(&leaf), self.strings.as_mut()) {
            (Some(s), Some(list)) => list.push(s.as_bytes().to_vec()),
            (Some(_), None) => {}
            (None, _) => {
                self.not_bytes.get_or_insert(i);
                self.strings = None;
            }
        }
    }

    /// The values as `datatype`; `name` is the input's, for errors.
    pub fn into_data(self, name: &str, datatype: &str) -> Result<Data, ApiError> {
        let bad = |i: usize| {
            ApiError::bad_request(
                name,
                format!("{name}: element {i} is not a {datatype} value"),
            )
        };
        match datatype {
            "UINT8" => match (self.not_uint8, self.small) {
                (None, Some(v)) => Ok(Data::U8(v)),
                (i, _) => Err(bad(i.unwrap_or(0))),
            },
            "FP32" => match (self.not_fp32, self.small, self.numbers) {
                (Some(i), _, _) => Err(bad(i)),
                (None, Some(v), _) => Ok(Data::F32(v.into_iter().map(f32::from).collect())),
                (None, None, Some(v)) => Ok(Data::F32(v)),
                (None, None, None) => Err(bad(0)),
            },
            "BYTES" => match (self.not_bytes, self.strings) {
                (None, Some(v)) => Ok(Data::Bytes(v)),
                (i, _) => Err(bad(i.unwrap_or(0))),
            },
            other => Err(ApiError::bad_request(
                name,
                format!("{name}: unsupported datatype {other}"),
            )),
        }
    }
}

fn leaf_str<'a>(leaf: &Leaf<'a>) -> Option<&'a str> {
    match leaf {
        Leaf::String(s) => Some(s),
        _ => None,
    }
}

/// Reads one JSON value into a [`JsonData`]: arrays are walked, anything else is a leaf.
struct Leaves<'a>(&'a mut JsonData);

impl<'de> DeserializeSeed<'de> for Leaves<'_> {
    type Value = ();

    fn deserialize<D: Deserializer<'de>>(self, deserializer: D) -> Result<(), D::Error> {
        deserializer.deserialize_any(self)
    }
}

impl<'de> Visitor<'de> for Leaves<'_> {
    type Value = ();

    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("a tensor's data")
    }

    fn visit_u64<E>(self, v: u64) -> Result<(), E> {
        self.0.push(match u8::try_from(v) {
            Ok(small) => Leaf::Small(small),
            Err(_) => Leaf::Number(v as f64),
        });
        Ok(())
    }

    fn visit_i64<E>(self, v: i64) -> Result<(), E> {
        // serde_json gives non-negative integers as u64, so this one is negative.
        self.0.push(Leaf::Number(v as f64));
        Ok(())
    }

    fn visit_f64<E>(self, v: f64) -> Result<(), E> {
        self.0.push(Leaf::Number(v));
        Ok(())
    }

    fn visit_str<E>(self, v: &str) -> Result<(), E> {
        self.0.push(Leaf::String(v));
        Ok(())
    }

    fn visit_bool<E>(self, _: bool) -> Result<(), E> {
        self.0.push(Leaf::Other);
        Ok(())
    }

    fn visit_unit<E>(self) -> Result<(), E> {
        self.0.push(Leaf::Other);
        Ok(())
    }

    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<(), A::Error> {
        while map
            .next_entry::<de::IgnoredAny, de::IgnoredAny>()?
            .is_some()
        {}
        self.0.push(Leaf::Other);
        Ok(())
    }

    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<(), A::Error> {
        while seq.next_element_seed(Leaves(self.0))?.is_some() {}
        Ok(())
    }
}

impl<'de> Deserialize<'de> for JsonData {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        let mut data = JsonData::new();
        Leaves(&mut data).deserialize(deserializer)?;
        Ok(data)
    }
}

/// An object's keys other than one, as JSON, and that key's value.
type Split<T> = (Map<String, Value>, Option<T>);

/// An object whose `key` is read as `T` and whose other keys are kept as JSON. A repeated key
/// keeps its last value, as a JSON tree does.
fn object_with<'de, A: MapAccess<'de>, T: Deserialize<'de>>(
    mut map: A,
    key: &str,
) -> Result<Split<T>, A::Error> {
    let mut fields = Map::new();
    let mut special = None;
    while let Some(k) = map.next_key::<String>()? {
        if k == key {
            special = Some(map.next_value()?);
        } else {
            fields.insert(k, map.next_value()?);
        }
    }
    Ok((fields, special))
}

/// A visitor's `visit_*` methods for scalars (and, with `seq`, for lists), each skipping its
/// value and answering `$value`: what a value of the wrong kind reads as.
macro_rules! otherwise {
    ($out:ty, $value:expr, seq) => {
        fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<$out, A::Error> {
            while seq.next_element::<de::IgnoredAny>()?.is_some() {}
            Ok($value)
        }
        otherwise!($out, $value);
    };
    ($out:ty, $value:expr) => {
        fn visit_u64<E>(self, _: u64) -> Result<$out, E> {
            Ok($value)
        }
        fn visit_i64<E>(self, _: i64) -> Result<$out, E> {
            Ok($value)
        }
        fn visit_f64<E>(self, _: f64) -> Result<$out, E> {
            Ok($value)
        }
        fn visit_str<E>(self, _: &str) -> Result<$out, E> {
            Ok($value)
        }
        fn visit_bool<E>(self, _: bool) -> Result<$out, E> {
            Ok($value)
        }
        fn visit_unit<E>(self) -> Result<$out, E> {
            Ok($value)
        }
    };
}

impl<'de> Deserialize<'de> for InputJson {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = InputJson;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str("an input tensor")
            }
            fn visit_map<A: MapAccess<'de>>(self, map: A) -> Result<InputJson, A::Error> {
                let (fields, data) = object_with(map, "data")?;
                Ok(InputJson {
                    fields: Some(fields),
                    data,
                })
            }
            otherwise!(
                InputJson,
                InputJson {
                    fields: None,
                    data: None
                },
                seq
            );
        }
        deserializer.deserialize_any(V)
    }
}

impl<'de> Deserialize<'de> for Inputs {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = Inputs;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str("a list of input tensors")
            }
            fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Inputs, A::Error> {
                let mut items = Vec::new();
                while let Some(item) = seq.next_element()? {
                    items.push(item);
                }
                Ok(Inputs::List(items))
            }
            fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Inputs, A::Error> {
                while map
                    .next_entry::<de::IgnoredAny, de::IgnoredAny>()?
                    .is_some()
                {}
                Ok(Inputs::NotAList)
            }
            otherwise!(Inputs, Inputs::NotAList);
        }
        deserializer.deserialize_any(V)
    }
}

impl<'de> Deserialize<'de> for InferBody {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = InferBody;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str("an inference request object")
            }
            fn visit_map<A: MapAccess<'de>>(self, map: A) -> Result<InferBody, A::Error> {
                let (fields, inputs) = object_with(map, "inputs")?;
                Ok(InferBody {
                    header: Value::Object(fields),
                    inputs: inputs.unwrap_or(Inputs::Absent),
                })
            }
            // A body that is JSON but not an object has no inputs.
            otherwise!(
                InferBody,
                InferBody {
                    header: Value::Null,
                    inputs: Inputs::Absent
                },
                seq
            );
        }
        deserializer.deserialize_any(V)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn data(json: &str, datatype: &str) -> Result<Data, String> {
        let leaves: JsonData = serde_json::from_str(json).unwrap();
        leaves.into_data("X", datatype).map_err(|e| e.message)
    }

    fn bad(i: usize, datatype: &str) -> Result<Data, String> {
        Err(format!("X: element {i} is not a {datatype} value"))
    }

    #[test]
    fn leaves_take_each_datatype_as_a_json_tree_would() {
        let nested = "[[1, 2], [3], []]";
        assert_eq!(data(nested, "UINT8"), Ok(Data::U8(vec![1, 2, 3])));
        assert_eq!(data(nested, "FP32"), Ok(Data::F32(vec![1.0, 2.0, 3.0])));
        assert_eq!(data(nested, "BYTES"), bad(0, "BYTES"));
        // A float, a negative or a large integer is FP32 but not UINT8, from its own index.
        let numbers = "[1, 2, 2.5, -3, 256, 18446744073709551615, 1e300]";
        assert_eq!(data(numbers, "UINT8"), bad(2, "UINT8"));
        let want = [
            1.0,
            2.0,
            2.5,
            -3.0,
            256.0,
            u64::MAX as f64 as f32,
            f32::INFINITY,
        ];
        assert_eq!(data(numbers, "FP32"), Ok(Data::F32(want.to_vec())));
        assert_eq!(data("[1.0]", "UINT8"), bad(0, "UINT8"));
        assert_eq!(
            data(r#"[["a"], "bc"]"#, "BYTES"),
            Ok(Data::Bytes(vec![b"a".to_vec(), b"bc".to_vec()]))
        );
        assert_eq!(data(r#"["a", 1]"#, "FP32"), bad(0, "FP32"));
        // Strings, null, bools and objects are no number; numbers no string.
        let mixed = r#"[7, "a", null, true, {"k": [1]}]"#;
        assert_eq!(data(mixed, "UINT8"), bad(1, "UINT8"));
        assert_eq!(data(mixed, "FP32"), bad(1, "FP32"));
        assert_eq!(data(mixed, "BYTES"), bad(0, "BYTES"));
        // A scalar is one element; an empty list none, of any type.
        assert_eq!(data("5", "UINT8"), Ok(Data::U8(vec![5])));
        assert_eq!(data("null", "FP32"), bad(0, "FP32"));
        assert_eq!(data("[]", "BYTES"), Ok(Data::Bytes(vec![])));
        assert_eq!(
            data("[1]", "INT64"),
            Err("X: unsupported datatype INT64".into())
        );
    }

    #[test]
    fn a_body_keeps_everything_but_inputs_as_json_and_notes_what_is_not_a_list() {
        let body: InferBody = serde_json::from_str(
            r#"{"id": "r1", "inputs": [3, {"name": "A", "data": [9], "data": [1, 2]}],
                "parameters": {"task": "plan"}}"#,
        )
        .unwrap();
        assert_eq!(
            body.header,
            serde_json::json!({"id": "r1", "parameters": {"task": "plan"}})
        );
        let Inputs::List(items) = body.inputs else {
            panic!("a list")
        };
        assert!(items[0].fields.is_none() && items[0].data.is_none());
        assert_eq!(items[1].fields.as_ref().unwrap()["name"], "A");
        // A repeated key keeps its last value, as a JSON tree does.
        let last: JsonData = serde_json::from_str("[1, 2]").unwrap();
        assert_eq!(items[1].data.as_ref(), Some(&last));
        for (json, not_a_list) in [(r#"{"inputs": 3}"#, true), (r#"{"inputs": {}}"#, true)] {
            let body: InferBody = serde_json::from_str(json).unwrap();
            assert_eq!(
                matches!(body.inputs, Inputs::NotAList),
                not_a_list,
                "{json}"
            );
        }
        for json in ["[1]", "\"x\"", "null", "{}"] {
            let body: InferBody = serde_json::from_str(json).unwrap();
            assert!(matches!(body.inputs, Inputs::Absent), "{json}");
        }
        assert!(serde_json::from_str::<InferBody>(r#"{"inputs": [1,"#).is_err());
    }
}
