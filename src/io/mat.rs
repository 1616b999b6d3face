//! MATLAB level-5 MAT-files (MATLAB's `save -v6` / `-v7`, SciPy's `scipy.io.savemat`): the
//! numeric and logical arrays of a file, by name. Enough for the DTU benchmark's `ObsMask*.mat`
//! and `Plane*.mat` (docs/evaluation_dtu.md).
//!
//! The format (MathWorks, "MAT-File Format", level 5): a 128-byte header whose last two bytes
//! tell the byte order (`IM` little-endian, `MI` big-endian), then data elements, each an 8-byte
//! tag (type, byte count) and its bytes. A variable is an `miMATRIX` element, or an
//! `miCOMPRESSED` element holding a zlib stream of one (`-v7`, `do_compression=True`). Inside an
//! `miMATRIX`: the array flags (class, logical and complex bits), the dimensions, the name and the
//! real part (then the imaginary part), each a sub-element padded to 8 bytes; a sub-element of at
//! most 4 bytes may use the 4-byte "small element" tag. The stored element type may be narrower
//! than the array's class (MATLAB writes a `double` array of small integers as `miUINT8`); the
//! values are converted to the class. Cells, structs, objects, character and sparse arrays are
//! skipped: asking for one by name is an error. Version 7.3 files are HDF5 and are refused with a
//! message saying so.
use std::io::Read;
use std::path::{Path, PathBuf};

use ndarray::{ArrayD, IxDyn, ShapeBuilder};

use crate::io::read_bytes;
use crate::{Error, Result};

const MI_INT8: u32 = 1;
const MI_UINT8: u32 = 2;
const MI_INT16: u32 = 3;
const MI_UINT16: u32 = 4;
const MI_INT32: u32 = 5;
const MI_UINT32: u32 = 6;
const MI_SINGLE: u32 = 7;
const MI_DOUBLE: u32 = 9;
const MI_INT64: u32 = 12;
const MI_UINT64: u32 = 13;
const MI_MATRIX: u32 = 14;
const MI_COMPRESSED: u32 = 15;

/// Array flags: bit 9 logical, bit 11 complex (the class is the low byte).
const FLAG_LOGICAL: u32 = 1 << 9;
const FLAG_COMPLEX: u32 = 1 << 11;

/// The class of a MATLAB array (the `mxCLASS` of its array flags).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MatClass {
    /// `double` (6).
    Double,
    /// `single` (7).
    Single,
    /// `int8` (8).
    Int8,
    /// `uint8` (9); logical arrays are `uint8` with the logical flag.
    UInt8,
    /// `int16` (10).
    Int16,
    /// `uint16` (11).
    UInt16,
    /// `int32` (12).
    Int32,
    /// `uint32` (13).
    UInt32,
    /// `int64` (14).
    Int64,
    /// `uint64` (15).
    UInt64,
    /// Anything else (cell 1, struct 2, object 3, char 4, sparse 5, function 16, opaque 17...),
    /// with its class number: skipped by the reader.
    Other(u8),
}

impl MatClass {
    fn from_code(code: u8) -> MatClass {
        match code {
            6 => MatClass::Double,
            7 => MatClass::Single,
            8 => MatClass::Int8,
            9 => MatClass::UInt8,
            10 => MatClass::Int16,
            11 => MatClass::UInt16,
            12 => MatClass::Int32,
            13 => MatClass::UInt32,
            14 => MatClass::Int64,
            15 => MatClass::UInt64,
            c => MatClass::Other(c),
        }
    }

    /// MATLAB's name of the class.
    pub fn name(self) -> &'static str {
        match self {
            MatClass::Double => "double",
            MatClass::Single => "single",
            MatClass::Int8 => "int8",
            MatClass::UInt8 => "uint8",
            MatClass::Int16 => "int16",
            MatClass::UInt16 => "uint16",
            MatClass::Int32 => "int32",
            MatClass::UInt32 => "uint32",
            MatClass::Int64 => "int64",
            MatClass::UInt64 => "uint64",
            MatClass::Other(1) => "cell",
            MatClass::Other(2) => "struct",
            MatClass::Other(3) => "object",
            MatClass::Other(4) => "char",
            MatClass::Other(5) => "sparse",
            MatClass::Other(_) => "unsupported class",
        }
    }
}

/// The real part of a numeric array in MATLAB's column-major order, in the array's class.
#[derive(Debug, Clone, PartialEq)]
pub enum MatData {
    /// `double`.
    Double(Vec<f64>),
    /// `single`.
    Single(Vec<f32>),
    /// `int8`.
    Int8(Vec<i8>),
    /// `uint8` and `logical`.
    UInt8(Vec<u8>),
    /// `int16`.
    Int16(Vec<i16>),
    /// `uint16`.
    UInt16(Vec<u16>),
    /// `int32`.
    Int32(Vec<i32>),
    /// `uint32`.
    UInt32(Vec<u32>),
    /// `int64`.
    Int64(Vec<i64>),
    /// `uint64`.
    UInt64(Vec<u64>),
}

impl MatData {
    /// The number of values.
    pub fn len(&self) -> usize {
        match self {
            MatData::Double(v) => v.len(),
            MatData::Single(v) => v.len(),
            MatData::Int8(v) => v.len(),
            MatData::UInt8(v) => v.len(),
            MatData::Int16(v) => v.len(),
            MatData::UInt16(v) => v.len(),
            MatData::Int32(v) => v.len(),
            MatData::UInt32(v) => v.len(),
            MatData::Int64(v) => v.len(),
            MatData::UInt64(v) => v.len(),
        }
    }

    /// True when there are no values.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Value `i` as f64 (64-bit integers above 2^53 round).
    fn get_f64(&self, i: usize) -> f64 {
        match self {
            MatData::Double(v) => v[i],
            MatData::Single(v) => v[i] as f64,
            MatData::Int8(v) => v[i] as f64,
            MatData::UInt8(v) => v[i] as f64,
            MatData::Int16(v) => v[i] as f64,
            MatData::UInt16(v) => v[i] as f64,
            MatData::Int32(v) => v[i] as f64,
            MatData::UInt32(v) => v[i] as f64,
            MatData::Int64(v) => v[i] as f64,
            MatData::UInt64(v) => v[i] as f64,
        }
    }

    /// Value `i` is not zero.
    fn get_bool(&self, i: usize) -> bool {
        match self {
            MatData::UInt8(v) => v[i] != 0,
            _ => self.get_f64(i) != 0.0,
        }
    }
}

/// One numeric or logical variable of a MAT-file.
#[derive(Debug, Clone, PartialEq)]
pub struct MatVar {
    /// The variable's name.
    pub name: String,
    /// Its class.
    pub class: MatClass,
    /// Logical (`true`/`false`) array: class `uint8` with the logical flag.
    pub logical: bool,
    /// Complex array (only the real part is kept).
    pub complex: bool,
    /// MATLAB's dimensions (at least 2: a scalar is 1x1, a row vector 1xN).
    pub dims: Vec<usize>,
    /// The real part, column-major (MATLAB's order: the first index varies fastest).
    pub data: MatData,
}

impl MatVar {
    /// The values as an f64 array of shape `dims`, indexed as in MATLAB less one:
    /// `a[[i, j, k]]` is MATLAB's `A(i+1, j+1, k+1)` (what `scipy.io.loadmat` returns).
    pub fn to_f64(&self) -> ArrayD<f64> {
        let n = self.data.len();
        let flat: Vec<f64> = (0..n).map(|i| self.data.get_f64(i)).collect();
        column_major(&self.dims, flat)
    }

    /// The values as a bool array (non-zero is true) of shape `dims`, indexed as
    /// [`MatVar::to_f64`].
    pub fn to_bool(&self) -> ArrayD<bool> {
        let n = self.data.len();
        let flat: Vec<bool> = (0..n).map(|i| self.data.get_bool(i)).collect();
        column_major(&self.dims, flat)
    }
}

/// A column-major vector as an array of shape `dims` (the length was checked when reading).
fn column_major<T>(dims: &[usize], flat: Vec<T>) -> ArrayD<T> {
    ArrayD::from_shape_vec(IxDyn(dims).f(), flat)
        .expect("a MAT variable's length is the product of its dimensions")
}

/// The variables of a MAT-file.
#[derive(Debug, Clone)]
pub struct MatFile {
    /// Where it was read from (named in errors).
    pub path: PathBuf,
    /// The numeric and logical variables, in file order.
    pub vars: Vec<MatVar>,
    /// Names and classes of the variables that were skipped (cells, structs, chars, ...).
    pub skipped: Vec<(String, MatClass)>,
}

impl MatFile {
    /// The variable `name`; an error naming the file and the variable when it is missing or not
    /// numeric.
    pub fn get(&self, name: &str) -> Result<&MatVar> {
        if let Some(v) = self.vars.iter().find(|v| v.name == name) {
            return Ok(v);
        }
        if let Some((_, class)) = self.skipped.iter().find(|(n, _)| n == name) {
            return Err(Error::invalid(
                &self.path,
                format!(
                    "variable {name:?} is a {} array; only numeric and logical arrays are read",
                    class.name()
                ),
            ));
        }
        let have: Vec<&str> = self.vars.iter().map(|v| v.name.as_str()).collect();
        Err(Error::invalid(
            &self.path,
            format!("no variable {name:?} (the file has {have:?})"),
        ))
    }

    /// The real variable `name` as f64 values with exactly `len` elements (any shape, column-major
    /// order), e.g. a 1x4 or 4x1 plane; an error naming the file and the variable otherwise.
    pub fn vector(&self, name: &str, len: usize) -> Result<Vec<f64>> {
        let v = self.get(name)?;
        if v.data.len() != len {
            return Err(Error::invalid(
                &self.path,
                format!(
                    "variable {name:?} has {} values ({}), expected {len}",
                    v.data.len(),
                    dims_text(&v.dims)
                ),
            ));
        }
        Ok(v.to_f64().iter().copied().collect())
    }

    /// The variable `name` as an f64 array of exactly the dimensions `dims`.
    pub fn array_f64(&self, name: &str, dims: &[usize]) -> Result<ArrayD<f64>> {
        let v = self.get(name)?;
        self.check_dims(v, dims)?;
        Ok(v.to_f64())
    }

    /// The variable `name` as a bool array with `ndim` dimensions (any sizes).
    pub fn array_bool(&self, name: &str, ndim: usize) -> Result<ArrayD<bool>> {
        let v = self.get(name)?;
        if v.dims.len() != ndim {
            return Err(Error::invalid(
                &self.path,
                format!(
                    "variable {name:?} is {}, expected {ndim} dimensions",
                    dims_text(&v.dims)
                ),
            ));
        }
        Ok(v.to_bool())
    }

    fn check_dims(&self, v: &MatVar, dims: &[usize]) -> Result<()> {
        if v.dims != dims {
            return Err(Error::invalid(
                &self.path,
                format!(
                    "variable {:?} is {}, expected {}",
                    v.name,
                    dims_text(&v.dims),
                    dims_text(dims)
                ),
            ));
        }
        Ok(())
    }
}

/// `2x3` for `[2, 3]`.
fn dims_text(dims: &[usize]) -> String {
    dims.iter()
        .map(|d| d.to_string())
        .collect::<Vec<_>>()
        .join("x")
}

/// Reads a level-5 MAT-file.
pub fn read_mat(path: &Path) -> Result<MatFile> {
    parse_mat_bytes(&read_bytes(path)?, path)
}

/// [`read_mat`] on bytes in memory; `origin` names them in errors.
pub fn parse_mat_bytes(bytes: &[u8], origin: &Path) -> Result<MatFile> {
    let err = |offset: usize, msg: String| Error::format(origin, offset as u64, msg);
    if bytes.len() < 128 {
        return Err(err(
            0,
            format!(
                "{} bytes: too short for a level-5 MAT-file header (128 bytes)",
                bytes.len()
            ),
        ));
    }
    let text = String::from_utf8_lossy(&bytes[..116]);
    let little = match &bytes[126..128] {
        b"IM" => true,
        b"MI" => false,
        _ => {
            return Err(err(
                126,
                "no endian indicator: not a level-5 MAT-file (MATLAB v4 files are not read)".into(),
            ))
        }
    };
    let rd = Reader { little, origin };
    let version = rd.u16(&bytes[124..126]);
    if version == 0x0200 || text.contains("MATLAB 7.3") {
        return Err(err(
            124,
            "a MATLAB 7.3 (HDF5) file; save it with `save -v7` to read it here".into(),
        ));
    }
    let mut file = MatFile {
        path: origin.to_path_buf(),
        vars: Vec::new(),
        skipped: Vec::new(),
    };
    let mut pos = 128;
    // Top-level elements are not padded (a compressed one ends where its byte count says).
    while pos + 8 <= bytes.len() {
        let (ty, n, data_at) = rd.tag(bytes, pos)?;
        let end = data_at
            .checked_add(n)
            .filter(|&e| e <= bytes.len())
            .ok_or_else(|| {
                err(
                    pos,
                    format!(
                        "element of {n} bytes runs past the end of the file ({} bytes)",
                        bytes.len()
                    ),
                )
            })?;
        match ty {
            MI_MATRIX => rd.matrix(&bytes[data_at..end], data_at, &mut file)?,
            MI_COMPRESSED => {
                let inner = inflate(&bytes[data_at..end])
                    .map_err(|m| err(data_at, format!("compressed variable: {m}")))?;
                let (ity, inn, iat) = rd.tag(&inner, 0).map_err(|_| {
                    err(data_at, "compressed variable: truncated element tag".into())
                })?;
                if ity != MI_MATRIX {
                    return Err(err(
                        data_at,
                        format!("compressed element holds type {ity}, expected miMATRIX (14)"),
                    ));
                }
                let iend = iat.checked_add(inn).filter(|&e| e <= inner.len()).ok_or_else(|| {
                    err(
                        data_at,
                        format!("compressed variable: element of {inn} bytes but {} inflated", inner.len()),
                    )
                })?;
                rd.matrix(&inner[iat..iend], data_at, &mut file)?;
            }
            other => {
                return Err(err(
                    pos,
                    format!("top-level element of type {other}; expected miMATRIX (14) or miCOMPRESSED (15)"),
                ))
            }
        }
        pos = end;
    }
    if pos != bytes.len() && bytes[pos..].iter().any(|&b| b != 0) {
        return Err(err(pos, "trailing bytes after the last element".into()));
    }
    Ok(file)
}

/// Inflates a zlib stream (the whole of it; MATLAB and SciPy write one variable per stream).
fn inflate(data: &[u8]) -> std::result::Result<Vec<u8>, String> {
    let mut out = Vec::new();
    flate2::read::ZlibDecoder::new(data)
        .read_to_end(&mut out)
        .map_err(|e| format!("zlib: {e}"))?;
    Ok(out)
}

/// Decodes in the file's byte order; `origin` names the file in errors.
struct Reader<'a> {
    little: bool,
    origin: &'a Path,
}

impl Reader<'_> {
    fn u16(&self, b: &[u8]) -> u16 {
        let a = [b[0], b[1]];
        if self.little {
            u16::from_le_bytes(a)
        } else {
            u16::from_be_bytes(a)
        }
    }

    fn u32(&self, b: &[u8]) -> u32 {
        let a = [b[0], b[1], b[2], b[3]];
        if self.little {
            u32::from_le_bytes(a)
        } else {
            u32::from_be_bytes(a)
        }
    }

    /// The tag at `pos`: (type, byte count, offset of the data). A small element (the upper 16
    /// bits of the first word non-zero) has its count there and its data in the tag's second word.
    fn tag(&self, bytes: &[u8], pos: usize) -> Result<(u32, usize, usize)> {
        let b = bytes
            .get(pos..pos + 8)
            .ok_or_else(|| Error::format(self.origin, pos as u64, "truncated element tag"))?;
        let w = self.u32(&b[..4]);
        if w >> 16 != 0 {
            let n = (w >> 16) as usize;
            if n > 4 {
                return Err(Error::format(
                    self.origin,
                    pos as u64,
                    format!("small data element of {n} bytes (at most 4)"),
                ));
            }
            return Ok((w & 0xffff, n, pos + 4));
        }
        Ok((w, self.u32(&b[4..8]) as usize, pos + 8))
    }

    /// The sub-element at `pos` of an `miMATRIX` body: (type, its bytes, offset of the next one,
    /// 8-byte aligned). `base` is the body's offset in the file, for errors.
    fn sub<'b>(
        &self,
        body: &'b [u8],
        pos: usize,
        base: usize,
        what: &str,
    ) -> Result<(u32, &'b [u8], usize)> {
        let bad = |msg: String| Error::format(self.origin, (base + pos) as u64, msg);
        if pos + 8 > body.len() {
            return Err(bad(format!("variable ends before its {what}")));
        }
        let (ty, n, at) = self.tag(body, pos)?;
        let end = at
            .checked_add(n)
            .filter(|&e| e <= body.len())
            .ok_or_else(|| {
                bad(format!(
                    "the {what} ({n} bytes) runs past the variable's end"
                ))
            })?;
        let next = if at == pos + 4 {
            pos + 8
        } else {
            end.div_ceil(8) * 8
        };
        Ok((ty, &body[at..end], next.min(body.len())))
    }

    /// Parses one `miMATRIX` body (`base` = its offset in the file, or of the compressed element
    /// that held it) into `file`.
    fn matrix(&self, body: &[u8], base: usize, file: &mut MatFile) -> Result<()> {
        if body.is_empty() {
            // An empty miMATRIX stands for an empty cell element; nothing to read.
            return Ok(());
        }
        let bad = |msg: String| Error::format(self.origin, base as u64, msg);
        let (ty, flags, pos) = self.sub(body, 0, base, "array flags")?;
        if ty != MI_UINT32 || flags.len() != 8 {
            return Err(bad(format!(
                "array flags of type {ty} and {} bytes (expected miUINT32, 8 bytes)",
                flags.len()
            )));
        }
        let word = self.u32(&flags[..4]);
        let class = MatClass::from_code((word & 0xff) as u8);
        let logical = word & FLAG_LOGICAL != 0;
        let complex = word & FLAG_COMPLEX != 0;
        let (ty, dims_raw, pos) = self.sub(body, pos, base, "dimensions")?;
        if ty != MI_INT32 || dims_raw.len() % 4 != 0 || dims_raw.len() < 8 {
            return Err(bad(format!(
                "dimensions of type {ty} and {} bytes (expected at least two miINT32)",
                dims_raw.len()
            )));
        }
        let mut dims = Vec::new();
        for c in dims_raw.chunks_exact(4) {
            let d = self.u32(c) as i32;
            if d < 0 {
                return Err(bad(format!("negative dimension {d}")));
            }
            dims.push(d as usize);
        }
        let (ty, name_raw, pos) = self.sub(body, pos, base, "name")?;
        if ty != MI_INT8 && ty != MI_UINT8 {
            return Err(bad(format!("array name of type {ty} (expected miINT8)")));
        }
        let name = String::from_utf8_lossy(name_raw).into_owned();
        if matches!(class, MatClass::Other(_)) {
            file.skipped.push((name, class));
            return Ok(());
        }
        let count = dims
            .iter()
            .try_fold(1usize, |a, &d| a.checked_mul(d))
            .ok_or_else(|| bad(format!("variable {name:?}: dimensions overflow")))?;
        let (ty, real, _) = self.sub(body, pos, base, "real part")?;
        let data = self
            .numeric(ty, real, class)
            .map_err(|m| bad(format!("variable {name:?}: {m}")))?;
        if data.len() != count {
            return Err(bad(format!(
                "variable {name:?}: {} values for dimensions {}",
                data.len(),
                dims_text(&dims)
            )));
        }
        file.vars.push(MatVar {
            name,
            class,
            logical,
            complex,
            dims,
            data,
        });
        Ok(())
    }

    /// Decodes `raw`, stored as element type `ty`, into the array's `class`.
    fn numeric(
        &self,
        ty: u32,
        raw: &[u8],
        class: MatClass,
    ) -> std::result::Result<MatData, String> {
        let size = match ty {
            MI_INT8 | MI_UINT8 => 1,
            MI_INT16 | MI_UINT16 => 2,
            MI_INT32 | MI_UINT32 | MI_SINGLE => 4,
            MI_DOUBLE | MI_INT64 | MI_UINT64 => 8,
            other => return Err(format!("data of element type {other} is not numeric")),
        };
        if raw.len() % size != 0 {
            return Err(format!(
                "{} bytes of element type {ty} ({size} bytes each)",
                raw.len()
            ));
        }
        let le = self.little;
        // One stored value of type `$t`, in the file's byte order.
        macro_rules! word {
            ($c:expr, $t:ty) => {{
                let a = $c.try_into().expect("chunks of the type's size");
                if le {
                    <$t>::from_le_bytes(a)
                } else {
                    <$t>::from_be_bytes(a)
                }
            }};
        }
        // A stored value as f64 (exact for every stored type except 64-bit integers > 2^53),
        // and as i128 for the integer classes, so that no integer is rounded through a float.
        let as_f64 = |c: &[u8]| -> f64 {
            match ty {
                MI_INT8 => c[0] as i8 as f64,
                MI_UINT8 => c[0] as f64,
                MI_INT16 => word!(c, i16) as f64,
                MI_UINT16 => word!(c, u16) as f64,
                MI_INT32 => word!(c, i32) as f64,
                MI_UINT32 => word!(c, u32) as f64,
                MI_SINGLE => word!(c, f32) as f64,
                MI_DOUBLE => word!(c, f64),
                MI_INT64 => word!(c, i64) as f64,
                _ => word!(c, u64) as f64,
            }
        };
        let as_int = |c: &[u8]| -> std::result::Result<i128, String> {
            Ok(match ty {
                MI_INT8 => c[0] as i8 as i128,
                MI_UINT8 => c[0] as i128,
                MI_INT16 => word!(c, i16) as i128,
                MI_UINT16 => word!(c, u16) as i128,
                MI_INT32 => word!(c, i32) as i128,
                MI_UINT32 => word!(c, u32) as i128,
                MI_INT64 => word!(c, i64) as i128,
                MI_UINT64 => word!(c, u64) as i128,
                _ => {
                    let v = as_f64(c);
                    if v.fract() != 0.0 || !v.is_finite() {
                        return Err(format!("{v} stored for an integer class"));
                    }
                    v as i128
                }
            })
        };
        let chunks = raw.chunks_exact(size);
        macro_rules! ints {
            ($variant:ident, $t:ty) => {{
                let mut out = Vec::with_capacity(chunks.len());
                for c in chunks {
                    let v = as_int(c)?;
                    out.push(
                        <$t>::try_from(v)
                            .map_err(|_| format!("{v} does not fit the class {}", class.name()))?,
                    );
                }
                MatData::$variant(out)
            }};
        }
        Ok(match class {
            MatClass::Double => MatData::Double(chunks.map(as_f64).collect()),
            MatClass::Single => MatData::Single(chunks.map(|c| as_f64(c) as f32).collect()),
            MatClass::Int8 => ints!(Int8, i8),
            MatClass::UInt8 => ints!(UInt8, u8),
            MatClass::Int16 => ints!(Int16, i16),
            MatClass::UInt16 => ints!(UInt16, u16),
            MatClass::Int32 => ints!(Int32, i32),
            MatClass::UInt32 => ints!(UInt32, u32),
            MatClass::Int64 => ints!(Int64, i64),
            MatClass::UInt64 => ints!(UInt64, u64),
            MatClass::Other(_) => unreachable!("non-numeric classes are skipped before"),
        })
    }
}
