//! openpi's wire format: msgpack with numpy arrays as maps (`openpi_client.msgpack_numpy`).
//!
//! An ndarray is a map of four keys written as msgpack bin: `__ndarray__` (true), `data`
//! (C-order bytes), `dtype` (numpy's `dtype.str`, e.g. `<f4`) and `shape`; a numpy scalar is
//! `__npgeneric__` / `data` / `dtype`. The encoder writes exactly what openpi's `packb` writes
//! (`../shared/vectors/openpi_msgpack.md`); the decoder reads from one received frame and
//! checks every length against the bytes that are really there before it allocates, so a
//! hostile length claim costs nothing. No pickle, no extension types.

use std::fmt;

const NDARRAY: &str = "__ndarray__";
const NPGENERIC: &str = "__npgeneric__";
/// Deeper nesting than any policy reply has: refused, so recursion stays bounded.
const MAX_DEPTH: usize = 32;

/// A decoded msgpack value, with numpy arrays and scalars recognised.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    Nil,
    Bool(bool),
    Int(i64),
    UInt(u64),
    F32(f32),
    F64(f64),
    Str(String),
    Bin(Vec<u8>),
    Array(Vec<Value>),
    /// Keys in the order they came.
    Map(Vec<(Value, Value)>),
    NdArray(NdArray),
    /// A numpy scalar: its dtype and its value as msgpack carried it.
    Scalar(DType, Box<Value>),
}

impl Value {
    pub fn str(s: &str) -> Value {
        Value::Str(s.to_owned())
    }

    /// The value of `key` in a map with string keys.
    pub fn get(&self, key: &str) -> Option<&Value> {
        match self {
            Value::Map(entries) => entries.iter().find(|(k, _)| k.as_text() == Some(key)).map(|(_, v)| v),
            _ => None,
        }
    }

    /// A str key, or a bin one holding UTF-8 (openpi writes its marker keys as bin).
    fn as_text(&self) -> Option<&str> {
        match self {
            Value::Str(s) => Some(s),
            Value::Bin(b) => std::str::from_utf8(b).ok(),
            _ => None,
        }
    }

    /// A number as f64 (ints, floats and numeric numpy scalars).
    pub fn as_f64(&self) -> Option<f64> {
        match self {
            Value::Int(i) => Some(*i as f64),
            Value::UInt(u) => Some(*u as f64),
            Value::F32(f) => Some(f64::from(*f)),
            Value::F64(f) => Some(*f),
            Value::Scalar(_, v) => v.as_f64(),
            _ => None,
        }
    }

    /// What kind of value this is, for error messages.
    pub fn kind(&self) -> String {
        match self {
            Value::Nil => "nil".into(),
            Value::Bool(_) => "a bool".into(),
            Value::Int(_) | Value::UInt(_) => "an integer".into(),
            Value::F32(_) | Value::F64(_) => "a float".into(),
            Value::Str(_) => "a string".into(),
            Value::Bin(_) => "bytes".into(),
            Value::Array(_) => "a list".into(),
            Value::Map(_) => "a map".into(),
            Value::NdArray(a) => format!("an array {} of shape {:?}", a.dtype, a.shape),
            Value::Scalar(d, _) => format!("a numpy scalar {d}"),
        }
    }
}

/// A numpy dtype this decoder accepts: booleans, integers and floats, either byte order.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DType {
    pub kind: Kind,
    pub bytes: usize,
    pub big_endian: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    Bool,
    Int,
    UInt,
    Float,
}

impl DType {
    pub const F32: DType = DType { kind: Kind::Float, bytes: 4, big_endian: false };
    pub const U8: DType = DType { kind: Kind::UInt, bytes: 1, big_endian: false };

    /// numpy's `dtype.str`; object, complex, void, string and date types are refused.
    pub fn parse(s: &str) -> Result<DType, String> {
        let mut chars = s.chars();
        let order = chars.next().ok_or("an empty dtype")?;
        let kind = chars.next().ok_or_else(|| format!("dtype {s:?} is not a numpy dtype string"))?;
        let big_endian = match order {
            '<' | '|' | '=' => false,
            '>' => true,
            _ => return Err(format!("dtype {s:?} is not a numpy dtype string")),
        };
        let kind = match kind {
            'b' => Kind::Bool,
            'i' => Kind::Int,
            'u' => Kind::UInt,
            'f' => Kind::Float,
            'O' => return Err("object arrays are refused (they would need pickle)".into()),
            'c' => return Err(format!("complex arrays ({s}) are refused")),
            'V' => return Err(format!("void arrays ({s}) are refused")),
            _ => return Err(format!("arrays of dtype {s} are refused; send numbers")),
        };
        let bytes: usize = chars.as_str().parse().map_err(|_| format!("dtype {s:?} is not a numpy dtype string"))?;
        let ok = match kind {
            Kind::Bool => bytes == 1,
            Kind::Int | Kind::UInt => matches!(bytes, 1 | 2 | 4 | 8),
            Kind::Float => matches!(bytes, 2 | 4 | 8),
        };
        if !ok {
            return Err(format!("dtype {s:?} has an impossible size"));
        }
        Ok(DType { kind, bytes, big_endian })
    }
}

impl fmt::Display for DType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let order = if self.bytes == 1 {
            '|'
        } else if self.big_endian {
            '>'
        } else {
            '<'
        };
        let kind = match self.kind {
            Kind::Bool => 'b',
            Kind::Int => 'i',
            Kind::UInt => 'u',
            Kind::Float => 'f',
        };
        write!(f, "{order}{kind}{}", self.bytes)
    }
}

/// A numpy array: C-order bytes of `dtype`, `data.len() == prod(shape) × itemsize`.
#[derive(Debug, Clone, PartialEq)]
pub struct NdArray {
    pub dtype: DType,
    pub shape: Vec<usize>,
    pub data: Vec<u8>,
}

impl NdArray {
    pub fn f32(shape: Vec<usize>, values: &[f32]) -> NdArray {
        NdArray { dtype: DType::F32, shape, data: values.iter().flat_map(|v| v.to_le_bytes()).collect() }
    }

    pub fn u8(shape: Vec<usize>, data: Vec<u8>) -> NdArray {
        NdArray { dtype: DType::U8, shape, data }
    }

    /// The values as f32, from any numeric dtype (float64 rounds, as numpy's `astype` does).
    pub fn to_f32(&self) -> Vec<f32> {
        let n = self.dtype.bytes;
        self.data
            .chunks_exact(n)
            .map(|c| {
                let mut b = [0u8; 8];
                b[..n].copy_from_slice(c);
                if self.dtype.big_endian {
                    b[..n].reverse();
                }
                match (self.dtype.kind, n) {
                    (Kind::Float, 2) => half_to_f32(u16::from_le_bytes([b[0], b[1]])),
                    (Kind::Float, 4) => f32::from_le_bytes([b[0], b[1], b[2], b[3]]),
                    (Kind::Float, _) => f64::from_le_bytes(b) as f32,
                    (Kind::Int, _) => sign_extend(u64::from_le_bytes(b), n) as f32,
                    (Kind::UInt | Kind::Bool, _) => u64::from_le_bytes(b) as f32,
                }
            })
            .collect()
    }
}

fn sign_extend(v: u64, bytes: usize) -> i64 {
    let shift = 64 - 8 * bytes as u32;
    ((v << shift) as i64) >> shift
}

fn half_to_f32(h: u16) -> f32 {
    let sign = if h & 0x8000 != 0 { -1.0 } else { 1.0 };
    let exp = i32::from((h >> 10) & 0x1f);
    let frac = f32::from(h & 0x3ff);
    match exp {
        0 => sign * frac * 2f32.powi(-24),
        31 if frac == 0.0 => sign * f32::INFINITY,
        31 => f32::NAN,
        e => sign * (1.0 + frac / 1024.0) * 2f32.powi(e - 15),
    }
}

/// Writes `value` as openpi's `packb` would.
pub fn encode(value: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    write(&mut out, value);
    out
}

fn write(out: &mut Vec<u8>, value: &Value) {
    use rmp::encode as e;
    // Writing to a Vec cannot fail.
    match value {
        Value::Nil => e::write_nil(out).expect("vec"),
        Value::Bool(b) => e::write_bool(out, *b).expect("vec"),
        Value::Int(i) => {
            let _ = e::write_sint(out, *i).expect("vec");
        }
        Value::UInt(u) => {
            let _ = e::write_uint(out, *u).expect("vec");
        }
        Value::F32(f) => e::write_f32(out, *f).expect("vec"),
        Value::F64(f) => e::write_f64(out, *f).expect("vec"),
        Value::Str(s) => e::write_str(out, s).expect("vec"),
        Value::Bin(b) => e::write_bin(out, b).expect("vec"),
        Value::Array(items) => {
            e::write_array_len(out, items.len() as u32).expect("vec");
            items.iter().for_each(|v| write(out, v));
        }
        Value::Map(entries) => {
            e::write_map_len(out, entries.len() as u32).expect("vec");
            for (k, v) in entries {
                write(out, k);
                write(out, v);
            }
        }
        Value::NdArray(a) => {
            e::write_map_len(out, 4).expect("vec");
            e::write_bin(out, NDARRAY.as_bytes()).expect("vec");
            e::write_bool(out, true).expect("vec");
            e::write_bin(out, b"data").expect("vec");
            e::write_bin(out, &a.data).expect("vec");
            e::write_bin(out, b"dtype").expect("vec");
            e::write_str(out, &a.dtype.to_string()).expect("vec");
            e::write_bin(out, b"shape").expect("vec");
            e::write_array_len(out, a.shape.len() as u32).expect("vec");
            for d in &a.shape {
                let _ = e::write_uint(out, *d as u64).expect("vec");
            }
        }
        Value::Scalar(dtype, v) => {
            e::write_map_len(out, 3).expect("vec");
            e::write_bin(out, NPGENERIC.as_bytes()).expect("vec");
            e::write_bool(out, true).expect("vec");
            e::write_bin(out, b"data").expect("vec");
            write(out, v);
            e::write_bin(out, b"dtype").expect("vec");
            e::write_str(out, &dtype.to_string()).expect("vec");
        }
    }
}

/// Why bytes are not an openpi message.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{0}")]
pub struct DecodeError(pub String);

/// Reads one value that must fill `bytes` exactly.
pub fn decode(bytes: &[u8]) -> Result<Value, DecodeError> {
    let mut r = Reader { bytes, at: 0 };
    let v = r.value(0)?;
    if r.at != bytes.len() {
        return Err(DecodeError(format!("{} bytes follow the message", bytes.len() - r.at)));
    }
    Ok(v)
}

struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
}

fn bad(why: impl Into<String>) -> DecodeError {
    DecodeError(why.into())
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], DecodeError> {
        let end = self.at.checked_add(n).filter(|e| *e <= self.bytes.len()).ok_or_else(|| {
            bad(format!("the message claims {n} bytes at offset {} but only {} remain", self.at, self.bytes.len() - self.at))
        })?;
        let out = &self.bytes[self.at..end];
        self.at = end;
        Ok(out)
    }

    fn be<const N: usize>(&mut self) -> Result<[u8; N], DecodeError> {
        Ok(self.take(N)?.try_into().expect("N bytes"))
    }

    fn len(&mut self, width: usize) -> Result<usize, DecodeError> {
        Ok(match width {
            1 => usize::from(self.be::<1>()?[0]),
            2 => usize::from(u16::from_be_bytes(self.be()?)),
            _ => u32::from_be_bytes(self.be()?) as usize,
        })
    }

    /// A count of items, each at least one byte: a count over the bytes left is a lie.
    fn count(&mut self, n: usize, per_item: usize) -> Result<usize, DecodeError> {
        let left = self.bytes.len() - self.at;
        if n.saturating_mul(per_item) > left {
            return Err(bad(format!("the message claims {n} items at offset {} but only {left} bytes remain", self.at)));
        }
        Ok(n)
    }

    fn value(&mut self, depth: usize) -> Result<Value, DecodeError> {
        use rmp::Marker as M;
        if depth > MAX_DEPTH {
            return Err(bad(format!("the message nests deeper than {MAX_DEPTH} levels")));
        }
        let marker = M::from_u8(self.be::<1>()?[0]);
        Ok(match marker {
            M::FixPos(v) => Value::UInt(u64::from(v)),
            M::FixNeg(v) => Value::Int(i64::from(v)),
            M::Null => Value::Nil,
            M::True => Value::Bool(true),
            M::False => Value::Bool(false),
            M::U8 => Value::UInt(u64::from(self.be::<1>()?[0])),
            M::U16 => Value::UInt(u64::from(u16::from_be_bytes(self.be()?))),
            M::U32 => Value::UInt(u64::from(u32::from_be_bytes(self.be()?))),
            M::U64 => Value::UInt(u64::from_be_bytes(self.be()?)),
            M::I8 => Value::Int(i64::from(i8::from_be_bytes(self.be()?))),
            M::I16 => Value::Int(i64::from(i16::from_be_bytes(self.be()?))),
            M::I32 => Value::Int(i64::from(i32::from_be_bytes(self.be()?))),
            M::I64 => Value::Int(i64::from_be_bytes(self.be()?)),
            M::F32 => Value::F32(f32::from_be_bytes(self.be()?)),
            M::F64 => Value::F64(f64::from_be_bytes(self.be()?)),
            M::FixStr(n) => self.string(usize::from(n))?,
            M::Str8 | M::Str16 | M::Str32 => {
                let n = self.len(match marker {
                    M::Str8 => 1,
                    M::Str16 => 2,
                    _ => 4,
                })?;
                self.string(n)?
            }
            M::Bin8 | M::Bin16 | M::Bin32 => {
                let n = self.len(match marker {
                    M::Bin8 => 1,
                    M::Bin16 => 2,
                    _ => 4,
                })?;
                Value::Bin(self.take(n)?.to_vec())
            }
            M::FixArray(n) => self.array(usize::from(n), depth)?,
            M::Array16 | M::Array32 => {
                let n = self.len(if marker == M::Array16 { 2 } else { 4 })?;
                self.array(n, depth)?
            }
            M::FixMap(n) => self.map(usize::from(n), depth)?,
            M::Map16 | M::Map32 => {
                let n = self.len(if marker == M::Map16 { 2 } else { 4 })?;
                self.map(n, depth)?
            }
            M::FixExt1 | M::FixExt2 | M::FixExt4 | M::FixExt8 | M::FixExt16 | M::Ext8 | M::Ext16 | M::Ext32 => {
                return Err(bad("msgpack extension types are refused"));
            }
            M::Reserved => return Err(bad(format!("byte 0xc1 at offset {} is not msgpack", self.at - 1))),
        })
    }

    fn string(&mut self, n: usize) -> Result<Value, DecodeError> {
        let at = self.at;
        let b = self.take(n)?;
        Ok(Value::Str(std::str::from_utf8(b).map_err(|_| bad(format!("the string at offset {at} is not UTF-8")))?.to_owned()))
    }

    fn array(&mut self, n: usize, depth: usize) -> Result<Value, DecodeError> {
        let n = self.count(n, 1)?;
        let mut items = Vec::with_capacity(n);
        for _ in 0..n {
            items.push(self.value(depth + 1)?);
        }
        Ok(Value::Array(items))
    }

    fn map(&mut self, n: usize, depth: usize) -> Result<Value, DecodeError> {
        let n = self.count(n, 2)?;
        let mut entries = Vec::with_capacity(n);
        for _ in 0..n {
            let k = self.value(depth + 1)?;
            let v = self.value(depth + 1)?;
            entries.push((k, v));
        }
        numpy(entries)
    }
}

/// A map that is an ndarray or a numpy scalar becomes one, checked; any other stays a map.
fn numpy(entries: Vec<(Value, Value)>) -> Result<Value, DecodeError> {
    let map = Value::Map(entries);
    let marked = |key| matches!(map.get(key), Some(Value::Bool(true)));
    let dtype = || match map.get("dtype") {
        Some(Value::Str(s)) => DType::parse(s).map_err(bad),
        Some(other) => Err(bad(format!("an array's dtype is {}, not a string", other.kind()))),
        None => Err(bad("an array has no dtype")),
    };
    if marked(NDARRAY) {
        let dtype = dtype()?;
        let shape = match map.get("shape") {
            Some(Value::Array(dims)) => dims
                .iter()
                .map(|d| match d {
                    Value::UInt(u) => usize::try_from(*u).map_err(|_| bad("an array dimension is too large")),
                    Value::Int(i) if *i >= 0 => Ok(*i as usize),
                    other => Err(bad(format!("an array dimension is {}", other.kind()))),
                })
                .collect::<Result<Vec<_>, _>>()?,
            _ => return Err(bad("an array has no shape list")),
        };
        let Some(Value::Bin(data)) = map.get("data") else { return Err(bad("an array's data is not bytes")) };
        let want = shape.iter().try_fold(dtype.bytes, |n, d| n.checked_mul(*d));
        if want != Some(data.len()) {
            let want = want.map(|w| w.to_string()).unwrap_or_else(|| "more than fits in memory".into());
            return Err(bad(format!("an array of shape {shape:?} and dtype {dtype} needs {want} bytes; it has {}", data.len())));
        }
        let Value::Map(mut entries) = map else { unreachable!("built above") };
        let data = match entries.iter_mut().find(|(k, _)| k.as_text() == Some("data")) {
            Some((_, Value::Bin(d))) => std::mem::take(d),
            _ => unreachable!("checked above"),
        };
        return Ok(Value::NdArray(NdArray { dtype, shape, data }));
    }
    if marked(NPGENERIC) {
        let dtype = dtype()?;
        let v = map.get("data").cloned().ok_or_else(|| bad("a numpy scalar has no data"))?;
        return Ok(Value::Scalar(dtype, Box::new(v)));
    }
    Ok(map)
}

#[cfg(test)]
mod tests {
    use super::*;

    // `../shared/vectors/openpi_msgpack.md`, written by openpi's own `packb`.
    const OBSERVATION: &str = "83ba6f62736572766174696f6e2f6a6f696e745f706f736974696f6e84c40b5f5f6e6461727261795f5fc3c40464617461c4080000003f000080bf\
c4056474797065a33c6634c40573686170659102bc6f62736572766174696f6e2f77726973745f696d6167655f6c65667484c40b5f5f6e646172\
7261795f5fc3c40464617461c406000000000000c4056474797065a37c7531c405736861706593010203a670726f6d7074a47069636b";
    const REPLY: &str = "83a7616374696f6e7384c40b5f5f6e6461727261795f5fc3c40464617461c4180000803f0000803f0000803f0000803f0000803f0000803fc405\
6474797065a33c6634c4057368617065920203ad706f6c6963795f74696d696e6781a8696e6665725f6d73cb4029000000000000ad7365727665\
725f74696d696e6782a8696e6665725f6d73cb402a000000000000ad707265765f746f74616c5f6d73cb4044200000000000";
    const SCALAR: &str = "83c40d5f5f6e7067656e657269635f5fc3c40464617461cb3ff8000000000000c4056474797065a33c6634";

    fn observation() -> Value {
        Value::Map(vec![
            (Value::str("observation/joint_position"), Value::NdArray(NdArray::f32(vec![2], &[0.5, -1.0]))),
            (Value::str("observation/wrist_image_left"), Value::NdArray(NdArray::u8(vec![1, 2, 3], vec![0; 6]))),
            (Value::str("prompt"), Value::str("pick")),
        ])
    }

    #[test]
    fn the_observation_encodes_to_openpis_bytes_and_back() {
        let bytes = hex::decode(OBSERVATION).unwrap();
        assert_eq!(bytes.len(), 171);
        assert_eq!(hex::encode(encode(&observation())), OBSERVATION);
        assert_eq!(decode(&bytes).unwrap(), observation());
    }

    #[test]
    fn the_reply_decodes_to_openpis_values_and_encodes_back() {
        let bytes = hex::decode(REPLY).unwrap();
        assert_eq!(bytes.len(), 166);
        let reply = decode(&bytes).unwrap();
        let Some(Value::NdArray(actions)) = reply.get("actions") else { panic!("{reply:?}") };
        assert_eq!((actions.dtype, actions.shape.clone()), (DType::F32, vec![2, 3]));
        assert_eq!(actions.to_f32(), vec![1.0; 6]);
        assert_eq!(reply.get("policy_timing").and_then(|t| t.get("infer_ms")).and_then(Value::as_f64), Some(12.5));
        let server = reply.get("server_timing").unwrap();
        assert_eq!(server.get("infer_ms").and_then(Value::as_f64), Some(13.0));
        assert_eq!(server.get("prev_total_ms").and_then(Value::as_f64), Some(40.25));
        assert_eq!(hex::encode(encode(&reply)), REPLY);
    }

    #[test]
    fn a_numpy_scalar_reads_back_as_float32() {
        let v = decode(&hex::decode(SCALAR).unwrap()).unwrap();
        assert_eq!(v, Value::Scalar(DType::F32, Box::new(Value::F64(1.5))));
        assert_eq!(v.as_f64(), Some(1.5));
        assert_eq!(hex::encode(encode(&v)), SCALAR);
    }

    #[test]
    fn marker_keys_may_be_str_and_other_dtypes_convert() {
        let with_str_keys = Value::Map(vec![
            (Value::str("__ndarray__"), Value::Bool(true)),
            (Value::str("data"), Value::Bin([1.5f64.to_be_bytes(), (-2.0f64).to_be_bytes()].concat())),
            (Value::str("dtype"), Value::str(">f8")),
            (Value::str("shape"), Value::Array(vec![Value::UInt(2)])),
        ]);
        let Value::NdArray(a) = decode(&encode(&with_str_keys)).unwrap() else { panic!() };
        assert_eq!(a.to_f32(), vec![1.5, -2.0]);
        let ints = NdArray { dtype: DType::parse("<i2").unwrap(), shape: vec![2], data: vec![0xff, 0xff, 7, 0] };
        assert_eq!(ints.to_f32(), vec![-1.0, 7.0]);
        assert_eq!(NdArray { dtype: DType::parse("<f2").unwrap(), shape: vec![1], data: vec![0x00, 0x3e] }.to_f32(), vec![1.5]);
    }

    fn array(dtype: &str, shape: Vec<u64>, data: Vec<u8>) -> Vec<u8> {
        encode(&Value::Map(vec![
            (Value::Bin(b"__ndarray__".to_vec()), Value::Bool(true)),
            (Value::Bin(b"data".to_vec()), Value::Bin(data)),
            (Value::Bin(b"dtype".to_vec()), Value::str(dtype)),
            (Value::Bin(b"shape".to_vec()), Value::Array(shape.into_iter().map(Value::UInt).collect())),
        ]))
    }

    #[test]
    fn hostile_messages_are_refused_without_allocating() {
        let refused = |bytes: &[u8], says: &str| {
            let e = decode(bytes).unwrap_err().0;
            assert!(e.contains(says), "{says}: {e}");
        };
        for (dtype, says) in [("|O", "object"), ("<c8", "complex"), ("|V4", "void"), ("<U4", "refused"), ("<f3", "impossible")] {
            refused(&array(dtype, vec![1], vec![0; 4]), says);
        }
        refused(&array("<f4", vec![2, 2], vec![0; 12]), "needs 16 bytes; it has 12");
        refused(&array("<f4", vec![u64::MAX, u64::MAX], vec![0; 4]), "more than fits");
        // A 1 GiB bin, string, list and map claimed in a few bytes.
        refused(&[0xc6, 0x40, 0, 0, 0, 1, 2], "claims 1073741824 bytes");
        refused(&[0xdb, 0x40, 0, 0, 0, b'a'], "claims 1073741824 bytes");
        refused(&[0xdd, 0x40, 0, 0, 0, 1], "claims 1073741824 items");
        refused(&[0xdf, 0x40, 0, 0, 0, 1, 1], "claims 1073741824 items");
        refused(&[0xc7, 1, 5, 0], "extension");
        refused(&[0xc1], "not msgpack");
        refused(&[0x91; 40].iter().copied().chain([0xc0]).collect::<Vec<_>>(), "deeper");
        refused(&[0xc0, 0xc0], "follow the message");
        refused(&[0xa2, 0xff, 0xfe], "not UTF-8");
        refused(&[], "only 0 remain");
    }
}
