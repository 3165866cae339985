//! openpi's msgpack NumPy convention, on top of `rmpv` values.
//!
//! An ndarray travels as a map with **bin** keys: `__ndarray__: true`, `data` (C-order bytes),
//! `dtype` (NumPy dtype string such as `"<f4"`, `"|u1"`), `shape` (array of ints). A NumPy scalar
//! is `{__npgeneric__: true, data: item, dtype}`. Ordinary dict keys are str. We read str keys in
//! the array maps too (lenient), and always write bin keys (what openpi's unpacker expects).

use std::collections::BTreeMap;

use rmpv::Value;

use super::error::echo;

/// Deepest nesting accepted, so hostile input cannot exhaust the stack.
const MAX_DEPTH: usize = 16;

/// A decoded NumPy array; its bytes match its dtype and shape (checked when decoding).
#[derive(Clone, Debug, PartialEq)]
pub struct NdArray {
    /// The NumPy dtype string, little-endian or byte-order free (`"<f4"`, `"|u1"`).
    pub dtype: String,
    /// The dimensions, outermost first (empty for a 0-d array).
    pub shape: Vec<usize>,
    /// The elements in C order, little-endian.
    pub data: Vec<u8>,
}

/// One observation entry after decoding.
#[derive(Clone, Debug, PartialEq)]
pub enum Item {
    /// An ndarray.
    Array(NdArray),
    /// A msgpack number or numeric NumPy scalar, as f64.
    Number(f64),
    /// A string (str, or bin that is valid UTF-8).
    Text(String),
    /// A boolean (or NumPy bool scalar).
    Bool(bool),
    /// A plain msgpack list of numbers (a Python list).
    List(Vec<f64>),
    /// Anything else (nil, a mixed list, binary that is not UTF-8, ...).
    Other,
}

/// Decodes one packed observation into flat keys; nested dicts are joined with `/` (as openpi's
/// transforms flatten them).
pub fn decode_observation(bytes: &[u8]) -> Result<BTreeMap<String, Item>, String> {
    let mut rd = bytes;
    let value = rmpv::decode::read_value_with_max_depth(&mut rd, MAX_DEPTH)
        .map_err(|e| format!("message is not valid msgpack: {e}"))?;
    if !rd.is_empty() {
        return Err(format!(
            "{} trailing bytes after the msgpack value",
            rd.len()
        ));
    }
    let Value::Map(entries) = value else {
        return Err("observation must be a msgpack map".into());
    };
    let mut out = BTreeMap::new();
    flatten("", entries, &mut out)?;
    Ok(out)
}

fn key_str(k: &Value) -> Option<&str> {
    match k {
        Value::String(s) => s.as_str(),
        Value::Binary(b) => std::str::from_utf8(b).ok(),
        _ => None,
    }
}

fn flatten(
    prefix: &str,
    entries: Vec<(Value, Value)>,
    out: &mut BTreeMap<String, Item>,
) -> Result<(), String> {
    for (k, v) in entries {
        let key = key_str(&k).ok_or("observation keys must be strings")?;
        let full = if prefix.is_empty() {
            key.to_string()
        } else {
            format!("{prefix}/{key}")
        };
        match v {
            Value::Map(inner) if is_tagged(&inner, "__ndarray__") => {
                out.insert(
                    full,
                    Item::Array(ndarray(inner).map_err(|e| format!("'{}': {e}", echo(key)))?),
                );
            }
            Value::Map(inner) if is_tagged(&inner, "__npgeneric__") => {
                out.insert(
                    full,
                    npgeneric(inner).map_err(|e| format!("'{}': {e}", echo(key)))?,
                );
            }
            Value::Map(inner) => flatten(&full, inner, out)?,
            other => {
                out.insert(full, plain(other));
            }
        }
    }
    Ok(())
}

fn plain(v: Value) -> Item {
    match v {
        Value::String(s) => s.into_str().map(Item::Text).unwrap_or(Item::Other),
        Value::Binary(b) => String::from_utf8(b).map(Item::Text).unwrap_or(Item::Other),
        Value::Boolean(b) => Item::Bool(b),
        Value::Array(items) => {
            let nums: Option<Vec<f64>> = items.iter().map(number).collect();
            nums.map(Item::List).unwrap_or(Item::Other)
        }
        v => number(&v).map(Item::Number).unwrap_or(Item::Other),
    }
}

fn number(v: &Value) -> Option<f64> {
    match v {
        Value::Integer(i) => i.as_f64(),
        Value::F32(f) => Some(*f as f64),
        Value::F64(f) => Some(*f),
        _ => None,
    }
}

fn is_tagged(entries: &[(Value, Value)], tag: &str) -> bool {
    entries
        .iter()
        .any(|(k, v)| key_str(k) == Some(tag) && matches!(v, Value::Boolean(true)))
}

fn field<'a>(entries: &'a [(Value, Value)], name: &str) -> Option<&'a Value> {
    entries
        .iter()
        .find(|(k, _)| key_str(k) == Some(name))
        .map(|(_, v)| v)
}

fn ndarray(entries: Vec<(Value, Value)>) -> Result<NdArray, String> {
    let dtype = match field(&entries, "dtype") {
        Some(Value::String(s)) => s.as_str().ok_or("dtype is not UTF-8")?.to_string(),
        Some(Value::Binary(b)) => String::from_utf8(b.clone()).map_err(|_| "dtype is not UTF-8")?,
        _ => return Err("ndarray without a dtype string".into()),
    };
    let shape = match field(&entries, "shape") {
        Some(Value::Array(dims)) => dims
            .iter()
            .map(|d| {
                d.as_u64()
                    .and_then(|d| usize::try_from(d).ok())
                    .ok_or("shape entries must be non-negative ints")
            })
            .collect::<Result<Vec<_>, _>>()?,
        _ => return Err("ndarray without a shape array".into()),
    };
    let width = dtype_width(&dtype)?;
    let count = shape
        .iter()
        .try_fold(1usize, |a, &d| a.checked_mul(d))
        .ok_or("shape overflows")?;
    let data = match entries
        .into_iter()
        .find(|(k, _)| key_str(k) == Some("data"))
        .map(|(_, v)| v)
    {
        Some(Value::Binary(b)) => b,
        _ => return Err("ndarray without binary data".into()),
    };
    let need = count.checked_mul(width).ok_or("shape overflows")?;
    if need != data.len() {
        return Err(format!(
            "ndarray data has {} bytes; shape {shape:?} of {} needs {need}",
            data.len(),
            echo(&dtype),
        ));
    }
    Ok(NdArray { dtype, shape, data })
}

fn npgeneric(entries: Vec<(Value, Value)>) -> Result<Item, String> {
    let dtype = field(&entries, "dtype")
        .and_then(key_str)
        .ok_or("scalar without a dtype")?;
    dtype_width(dtype)?;
    match field(&entries, "data") {
        Some(Value::Boolean(b)) => Ok(Item::Bool(*b)),
        Some(v) => number(v)
            .map(Item::Number)
            .ok_or_else(|| "scalar data is not a number".into()),
        None => Err("scalar without data".into()),
    }
}

/// Byte width of the numeric dtypes we accept; kinds V, O, c (and strings) are refused as openpi's
/// packer refuses them.
fn dtype_width(dtype: &str) -> Result<usize, String> {
    let body = dtype.trim_start_matches(['<', '|', '=']);
    if dtype.starts_with('>') {
        return Err(format!("big-endian dtype {} is not supported", echo(dtype)));
    }
    match body {
        "u1" | "i1" | "b1" => Ok(1),
        "u2" | "i2" | "f2" => Ok(2),
        "u4" | "i4" | "f4" => Ok(4),
        "u8" | "i8" | "f8" => Ok(8),
        _ => Err(format!("unsupported dtype {}", echo(dtype))),
    }
}

impl NdArray {
    /// Number of elements (the product of the shape; 1 for a 0-d array).
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    /// Whether the array has no elements.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn kind(&self) -> &str {
        self.dtype.trim_start_matches(['<', '|', '='])
    }

    /// All elements as f64 (C order).
    pub fn to_f64(&self) -> Vec<f64> {
        let d = &self.data;
        macro_rules! conv {
            ($t:ty, $n:expr) => {
                d.chunks_exact($n)
                    .map(|c| <$t>::from_le_bytes(c.try_into().unwrap()) as f64)
                    .collect()
            };
        }
        match self.kind() {
            "u1" => d.iter().map(|&b| b as f64).collect(),
            "i1" => d.iter().map(|&b| b as i8 as f64).collect(),
            "b1" => d.iter().map(|&b| (b != 0) as u8 as f64).collect(),
            "u2" => conv!(u16, 2),
            "i2" => conv!(i16, 2),
            "f2" => d
                .chunks_exact(2)
                .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f64())
                .collect(),
            "u4" => conv!(u32, 4),
            "i4" => conv!(i32, 4),
            "f4" => conv!(f32, 4),
            "u8" => conv!(u64, 8),
            "i8" => conv!(i64, 8),
            "f8" => conv!(f64, 8),
            _ => vec![],
        }
    }

    /// Whether the dtype is a float (`f2`, `f4`, `f8`).
    pub fn is_float(&self) -> bool {
        self.kind().starts_with('f')
    }

    /// Whether the dtype is `u1` (image bytes).
    pub fn is_u8(&self) -> bool {
        self.kind() == "u1"
    }
}

/// Packs an f32 array the way openpi's `pack_array` does (bin keys).
pub fn pack_f32_array(values: &[f32], shape: &[usize]) -> Value {
    let mut data = Vec::with_capacity(values.len() * 4);
    for v in values {
        data.extend_from_slice(&v.to_le_bytes());
    }
    Value::Map(vec![
        (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
        (Value::Binary(b"data".to_vec()), Value::Binary(data)),
        (
            Value::Binary(b"dtype".to_vec()),
            Value::String("<f4".into()),
        ),
        (
            Value::Binary(b"shape".to_vec()),
            Value::Array(shape.iter().map(|&d| Value::from(d as u64)).collect()),
        ),
    ])
}

/// Packs an ndarray of raw bytes (test and client helper).
pub fn pack_array(dtype: &str, shape: &[usize], data: Vec<u8>) -> Value {
    Value::Map(vec![
        (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
        (Value::Binary(b"data".to_vec()), Value::Binary(data)),
        (
            Value::Binary(b"dtype".to_vec()),
            Value::String(dtype.into()),
        ),
        (
            Value::Binary(b"shape".to_vec()),
            Value::Array(shape.iter().map(|&d| Value::from(d as u64)).collect()),
        ),
    ])
}

/// Serialises a value.
pub fn encode(value: &Value) -> Vec<u8> {
    let mut buf = Vec::new();
    // Writing into a Vec cannot fail.
    rmpv::encode::write_value(&mut buf, value).expect("write to Vec");
    buf
}

/// Reads back a packed ndarray (for clients and tests).
pub fn unpack_array(value: &Value) -> Result<NdArray, String> {
    match value {
        Value::Map(entries) if is_tagged(entries, "__ndarray__") => ndarray(entries.clone()),
        _ => Err("not an ndarray map".into()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn obs(entries: Vec<(&str, Value)>) -> Vec<u8> {
        encode(&Value::Map(
            entries
                .into_iter()
                .map(|(k, v)| (Value::from(k), v))
                .collect(),
        ))
    }

    #[test]
    fn decodes_arrays_scalars_strings_and_nesting() {
        let f8: Vec<u8> = [1.5f64, -2.0]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        let scalar = Value::Map(vec![
            (
                Value::Binary(b"__npgeneric__".to_vec()),
                Value::Boolean(true),
            ),
            (Value::Binary(b"data".to_vec()), Value::F64(0.25)),
            (Value::Binary(b"dtype".to_vec()), Value::from("<f8")),
        ]);
        let bytes = obs(vec![
            ("observation/joint_position", pack_array("<f8", &[2], f8)),
            ("observation/gripper_position", scalar),
            ("img", pack_array("|u1", &[2, 2, 3], vec![7; 12])),
            ("prompt", Value::from("go")),
            (
                "nested",
                Value::Map(vec![(
                    Value::from("list"),
                    Value::Array(vec![Value::from(1), Value::F32(2.5)]),
                )]),
            ),
        ]);
        let m = decode_observation(&bytes).unwrap();
        match &m["observation/joint_position"] {
            Item::Array(a) => assert_eq!(a.to_f64(), vec![1.5, -2.0]),
            other => panic!("{other:?}"),
        }
        assert_eq!(m["observation/gripper_position"], Item::Number(0.25));
        match &m["img"] {
            Item::Array(a) => {
                assert!(a.is_u8());
                assert_eq!(a.shape, vec![2, 2, 3]);
            }
            other => panic!("{other:?}"),
        }
        assert_eq!(m["prompt"], Item::Text("go".into()));
        assert_eq!(m["nested/list"], Item::List(vec![1.0, 2.5]));
    }

    #[test]
    fn refuses_garbage_and_inconsistent_arrays() {
        assert!(decode_observation(b"\xc1\xc1garbage").is_err());
        assert!(decode_observation(&encode(&Value::from(3)))
            .unwrap_err()
            .contains("map"));
        let mut trailing = obs(vec![("a", Value::from(1))]);
        trailing.push(0);
        assert!(decode_observation(&trailing)
            .unwrap_err()
            .contains("trailing"));
        let short = obs(vec![("x", pack_array("<f4", &[3], vec![0; 8]))]);
        assert!(decode_observation(&short).unwrap_err().contains("needs 12"));
        let complex = obs(vec![("x", pack_array("<c8", &[1], vec![0; 8]))]);
        assert!(decode_observation(&complex)
            .unwrap_err()
            .contains("unsupported dtype"));
        let objects = obs(vec![("x", pack_array("|O", &[1], vec![0; 8]))]);
        assert!(decode_observation(&objects).is_err());
        // Deep nesting is refused rather than recursing without bound.
        let mut deep = Value::from(1);
        for _ in 0..100 {
            deep = Value::Array(vec![deep]);
        }
        assert!(decode_observation(&obs(vec![("d", deep)])).is_err());
    }

    #[test]
    fn packed_f32_round_trips_with_bin_keys() {
        let v = pack_f32_array(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0], &[2, 3]);
        if let Value::Map(entries) = &v {
            assert!(entries.iter().all(|(k, _)| matches!(k, Value::Binary(_))));
        }
        let a = unpack_array(&v).unwrap();
        assert_eq!(a.shape, vec![2, 3]);
        assert_eq!(a.to_f64(), vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
    }
}
