//! PLY point clouds. The writer writes binary little-endian `x y z` (float), optional `nx ny nz`
//! (float) and optional `red green blue` (uchar). The reader accepts `ascii`,
//! `binary_little_endian` and `binary_big_endian` files whose `vertex` element has at least
//! `x y z`, any scalar property types, colours as `red/green/blue` or `r/g/b` (float colours are
//! read as 0-1 and scaled by 255), and normals `nx/ny/nz`. Other elements (faces, ...) before the
//! vertices are skipped, those after them ignored.
use std::io::Write;
use std::path::Path;

use crate::io::{atomic_write, read_bytes};
use crate::{Error, Result};

/// Points with optional per-point normals and colours (same length as `points`).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PointCloud {
    /// `[x, y, z]` per point.
    pub points: Vec<[f32; 3]>,
    /// Unit normals, if any.
    pub normals: Option<Vec<[f32; 3]>>,
    /// 8-bit RGB, if any.
    pub colors: Option<Vec<[u8; 3]>>,
}

/// Reads a PLY file.
pub fn read_ply(path: &Path) -> Result<PointCloud> {
    parse_ply_bytes(&read_bytes(path)?, path)
}

/// Writes `cloud` as binary little-endian PLY.
pub fn write_ply(path: &Path, cloud: &PointCloud) -> Result<()> {
    let n = cloud.points.len();
    if cloud.normals.as_ref().is_some_and(|v| v.len() != n) {
        return Err(Error::invalid(path, "the normals are not one per point"));
    }
    if cloud.colors.as_ref().is_some_and(|v| v.len() != n) {
        return Err(Error::invalid(path, "the colours are not one per point"));
    }
    atomic_write(path, |w| {
        w.write_all(ply_header(n, cloud.normals.is_some(), cloud.colors.is_some()).as_bytes())?;
        write_ply_records(w, cloud)
    })
}

/// The header of a binary little-endian PLY of `n` points (`x y z` float, then `nx ny nz` float
/// and `red green blue` uchar when asked), as [`write_ply`] writes it.
pub fn ply_header(n: usize, normals: bool, colors: bool) -> String {
    let mut header = format!(
        "ply\nformat binary_little_endian 1.0\nelement vertex {n}\n\
         property float x\nproperty float y\nproperty float z\n"
    );
    if normals {
        header += "property float nx\nproperty float ny\nproperty float nz\n";
    }
    if colors {
        header += "property uchar red\nproperty uchar green\nproperty uchar blue\n";
    }
    header + "end_header\n"
}

/// The vertex records of `cloud` for the body of a PLY with [`ply_header`]`(n, normals present,
/// colours present)`: 12, 24 or 27 bytes per point.
pub fn ply_records(cloud: &PointCloud) -> Vec<u8> {
    let size = record_size(cloud);
    // Filled record by record at constant offsets: a fused cloud has tens of millions of points,
    // and a `write_all` per record is a `memcpy` call per record.
    let mut out = vec![0u8; cloud.points.len() * size];
    for (i, rec) in out.chunks_exact_mut(size).enumerate() {
        encode_record(rec, cloud, i);
    }
    out
}

/// Writes the records of [`ply_records`] to `w`, one point at a time (no copy of the cloud).
pub fn write_ply_records(w: &mut impl Write, cloud: &PointCloud) -> std::io::Result<()> {
    let mut rec = [0u8; 27];
    let size = record_size(cloud);
    for i in 0..cloud.points.len() {
        encode_record(&mut rec[..size], cloud, i);
        w.write_all(&rec[..size])?;
    }
    Ok(())
}

/// The bytes of one record of `cloud`: 12, 24 or 27.
fn record_size(cloud: &PointCloud) -> usize {
    12 + cloud.normals.as_ref().map_or(0, |_| 12) + cloud.colors.as_ref().map_or(0, |_| 3)
}

/// Point `i` of `cloud` as one record (`rec` is 12, 24 or 27 bytes, as the cloud's arrays ask).
#[inline(always)]
fn encode_record(rec: &mut [u8], cloud: &PointCloud, i: usize) {
    fn put(rec: &mut [u8], v: &[f32; 3]) {
        for (k, x) in v.iter().enumerate() {
            rec[4 * k..4 * k + 4].copy_from_slice(&x.to_le_bytes());
        }
    }
    put(&mut rec[..12], &cloud.points[i]);
    let mut len = 12;
    if let Some(normals) = &cloud.normals {
        put(&mut rec[12..24], &normals[i]);
        len = 24;
    }
    if let Some(colors) = &cloud.colors {
        rec[len..len + 3].copy_from_slice(&colors[i]);
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Scalar {
    fn parse(name: &str) -> Option<Scalar> {
        Some(match name {
            "char" | "int8" => Scalar::I8,
            "uchar" | "uint8" => Scalar::U8,
            "short" | "int16" => Scalar::I16,
            "ushort" | "uint16" => Scalar::U16,
            "int" | "int32" => Scalar::I32,
            "uint" | "uint32" => Scalar::U32,
            "float" | "float32" => Scalar::F32,
            "double" | "float64" => Scalar::F64,
            _ => return None,
        })
    }
    fn size(self) -> usize {
        match self {
            Scalar::I8 | Scalar::U8 => 1,
            Scalar::I16 | Scalar::U16 => 2,
            Scalar::I32 | Scalar::U32 | Scalar::F32 => 4,
            Scalar::F64 => 8,
        }
    }
    fn is_float(self) -> bool {
        matches!(self, Scalar::F32 | Scalar::F64)
    }
    /// Decodes one value from exactly `self.size()` bytes.
    fn decode(self, b: &[u8], little: bool) -> f64 {
        macro_rules! num {
            ($t:ty, $n:expr) => {{
                let mut a = [0u8; $n];
                a.copy_from_slice(b);
                (if little {
                    <$t>::from_le_bytes(a)
                } else {
                    <$t>::from_be_bytes(a)
                }) as f64
            }};
        }
        match self {
            Scalar::I8 => b[0] as i8 as f64,
            Scalar::U8 => b[0] as f64,
            Scalar::I16 => num!(i16, 2),
            Scalar::U16 => num!(u16, 2),
            Scalar::I32 => num!(i32, 4),
            Scalar::U32 => num!(u32, 4),
            Scalar::F32 => num!(f32, 4),
            Scalar::F64 => num!(f64, 8),
        }
    }
}

#[derive(Debug)]
enum Property {
    Scalar(Scalar, String),
    List(Scalar, Scalar),
}

#[derive(Debug)]
struct Element {
    name: String,
    count: usize,
    properties: Vec<Property>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Encoding {
    Ascii,
    Binary { little: bool },
}

/// Where the vertex properties we want sit in a record (property indices).
struct Slots {
    xyz: [usize; 3],
    normal: Option<[usize; 3]>,
    color: Option<[usize; 3]>,
}

fn find_slots(vertex: &Element, origin: &Path, line: usize) -> Result<Slots> {
    let index = |names: &[&str]| {
        vertex.properties.iter().position(|p| match p {
            Property::Scalar(_, n) => names.contains(&n.as_str()),
            Property::List(..) => false,
        })
    };
    let triple = |a: &[&str], b: &[&str], c: &[&str]| match (index(a), index(b), index(c)) {
        (Some(x), Some(y), Some(z)) => Some([x, y, z]),
        _ => None,
    };
    let xyz = triple(&["x"], &["y"], &["z"]).ok_or_else(|| {
        Error::parse(
            origin,
            line,
            "the vertex element lacks one of the scalar properties x, y, z",
        )
    })?;
    Ok(Slots {
        xyz,
        normal: triple(&["nx"], &["ny"], &["nz"]),
        color: triple(&["red", "r"], &["green", "g"], &["blue", "b"]),
    })
}

/// [`read_ply`] on bytes already in memory; `origin` names them in errors.
pub fn parse_ply_bytes(bytes: &[u8], origin: &Path) -> Result<PointCloud> {
    let builder = visit_vertices(bytes, origin, CloudBuilder::new, CloudBuilder::push)?;
    Ok(builder.cloud)
}

/// The `x y z` of the vertices of a PLY file in double precision: the file's own values, so that
/// a cloud stored as `double` is not rounded to float (the DTU evaluation reads clouds so).
pub fn read_ply_xyz_f64(path: &Path) -> Result<Vec<[f64; 3]>> {
    parse_ply_xyz_f64(&read_bytes(path)?, path)
}

/// [`read_ply_xyz_f64`] on bytes already in memory; `origin` names them in errors.
pub fn parse_ply_xyz_f64(bytes: &[u8], origin: &Path) -> Result<Vec<[f64; 3]>> {
    let (_, points) = visit_vertices(
        bytes,
        origin,
        |_, slots, cap| (slots.xyz, Vec::with_capacity(cap)),
        |(xyz, points): &mut ([usize; 3], Vec<[f64; 3]>), rec| points.push(xyz.map(|i| rec[i])),
    )?;
    Ok(points)
}

/// Parses the header, makes the state with `init(vertex element, slots, capacity)`, then calls
/// `push(state, record)` for every vertex record (one f64 per property, lists as NaN).
fn visit_vertices<S>(
    bytes: &[u8],
    origin: &Path,
    init: impl FnOnce(&Element, Slots, usize) -> S,
    mut push: impl FnMut(&mut S, &[f64]),
) -> Result<S> {
    let header = parse_header(bytes, origin)?;
    let elements = &header.elements;
    let Some(vi) = elements.iter().position(|e| e.name == "vertex") else {
        return Err(Error::parse(
            origin,
            header.lines,
            "the header has no vertex element",
        ));
    };
    let slots = find_slots(&elements[vi], origin, header.vertex_line)?;
    // Every record takes at least a byte, so a lying count cannot make us allocate beyond the file.
    let cap = elements[vi].count.min(bytes.len() - header.data_start);
    let mut state = init(&elements[vi], slots, cap);
    // The elements before the vertices are read and dropped; those after are never reached.
    let records = &elements[..=vi];
    let mut on_record = |ei: usize, rec: &[f64]| {
        if ei == vi {
            push(&mut state, rec);
        }
    };
    match header.encoding {
        Encoding::Binary { little } => read_binary(
            bytes,
            header.data_start,
            records,
            little,
            origin,
            &mut on_record,
        )?,
        Encoding::Ascii => {
            let text = String::from_utf8_lossy(&bytes[header.data_start..]);
            read_ascii(&text, header.lines, records, origin, &mut on_record)?
        }
    }
    Ok(state)
}

/// A PLY header: the encoding, the elements with their properties, the line of the vertex
/// element, the header's line count and the offset of the first data byte.
struct Header {
    encoding: Encoding,
    elements: Vec<Element>,
    vertex_line: usize,
    lines: usize,
    data_start: usize,
}

/// Reads the header: text lines up to and including "end_header\n".
fn parse_header(bytes: &[u8], origin: &Path) -> Result<Header> {
    let mut pos = 0;
    let mut line_no = 0;
    let mut encoding = None;
    let mut elements: Vec<Element> = Vec::new();
    let mut vertex_line = 0;
    loop {
        let Some(len) = bytes[pos..].iter().position(|&b| b == b'\n') else {
            return Err(Error::parse(
                origin,
                line_no + 1,
                "truncated header: no end_header line",
            ));
        };
        line_no += 1;
        let raw = &bytes[pos..pos + len];
        pos += len + 1;
        let line = String::from_utf8_lossy(raw);
        let words: Vec<&str> = line.split_whitespace().collect();
        let bad = |msg: String| Error::parse(origin, line_no, msg);
        if line_no == 1 {
            if words != ["ply"] {
                return Err(bad(format!(
                    "not a PLY file: the first line is {:?}, expected \"ply\"",
                    line.trim_end()
                )));
            }
            continue;
        }
        match words.as_slice() {
            [] => {}
            ["comment", ..] | ["obj_info", ..] => {}
            ["format", fmt, _version] => {
                encoding = Some(match *fmt {
                    "ascii" => Encoding::Ascii,
                    "binary_little_endian" => Encoding::Binary { little: true },
                    "binary_big_endian" => Encoding::Binary { little: false },
                    other => return Err(bad(format!("unknown PLY format {other:?}"))),
                })
            }
            ["element", name, count] => {
                let count = count.parse().map_err(|_| {
                    bad(format!(
                        "the element count {count:?} is not a non-negative integer"
                    ))
                })?;
                if *name == "vertex" {
                    vertex_line = line_no;
                }
                elements.push(Element {
                    name: name.to_string(),
                    count,
                    properties: Vec::new(),
                });
            }
            ["property", "list", count_ty, item_ty, _name] => {
                let (Some(c), Some(i)) = (Scalar::parse(count_ty), Scalar::parse(item_ty)) else {
                    return Err(bad(format!(
                        "unknown list property types {count_ty} {item_ty}"
                    )));
                };
                if c.is_float() {
                    return Err(bad(format!("a list count cannot be of type {count_ty}")));
                }
                elements
                    .last_mut()
                    .ok_or_else(|| bad("a property before any element".into()))?
                    .properties
                    .push(Property::List(c, i));
            }
            ["property", ty, name] => {
                let s = Scalar::parse(ty)
                    .ok_or_else(|| bad(format!("unknown property type {ty:?}")))?;
                elements
                    .last_mut()
                    .ok_or_else(|| bad("a property before any element".into()))?
                    .properties
                    .push(Property::Scalar(s, name.to_string()));
            }
            ["end_header"] => break,
            _ => return Err(bad(format!("unexpected header line {:?}", line.trim_end()))),
        }
    }
    let encoding =
        encoding.ok_or_else(|| Error::parse(origin, line_no, "the header has no format line"))?;
    Ok(Header {
        encoding,
        elements,
        vertex_line,
        lines: line_no,
        data_start: pos,
    })
}

/// The cloud being filled from vertex records (one f64 per property, lists as NaN).
struct CloudBuilder {
    cloud: PointCloud,
    slots: Slots,
    /// Per colour channel: stored as a float in [0, 1] (else an integer in [0, 255]).
    color_is_float: Option<[bool; 3]>,
}

impl CloudBuilder {
    fn new(vertex: &Element, slots: Slots, cap: usize) -> Self {
        let color_is_float = slots.color.map(|c| {
            c.map(|i| matches!(&vertex.properties[i], Property::Scalar(s, _) if s.is_float()))
        });
        CloudBuilder {
            cloud: PointCloud {
                points: Vec::with_capacity(cap),
                normals: slots.normal.map(|_| Vec::with_capacity(cap)),
                colors: slots.color.map(|_| Vec::with_capacity(cap)),
            },
            slots,
            color_is_float,
        }
    }

    fn push(&mut self, rec: &[f64]) {
        let slots = &self.slots;
        self.cloud.points.push(slots.xyz.map(|i| rec[i] as f32));
        if let (Some(ns), Some(idx)) = (self.cloud.normals.as_mut(), slots.normal) {
            ns.push(idx.map(|i| rec[i] as f32));
        }
        if let (Some(cs), Some(idx), Some(fl)) =
            (self.cloud.colors.as_mut(), slots.color, self.color_is_float)
        {
            let mut c = [0u8; 3];
            for k in 0..3 {
                let v = if fl[k] {
                    rec[idx[k]] * 255.0
                } else {
                    rec[idx[k]]
                };
                c[k] = v.round().clamp(0.0, 255.0) as u8;
            }
            cs.push(c);
        }
    }
}

/// Reads the binary records of `elements` from `pos`, calling `record(element index, values)`.
fn read_binary(
    bytes: &[u8],
    mut pos: usize,
    elements: &[Element],
    little: bool,
    origin: &Path,
    record: &mut dyn FnMut(usize, &[f64]),
) -> Result<()> {
    let mut rec = Vec::new();
    for (ei, el) in elements.iter().enumerate() {
        for k in 0..el.count {
            rec.clear();
            let truncated = || {
                Error::format(
                    origin,
                    bytes.len() as u64,
                    format!(
                        "truncated: the header says {} {} records but the data ends in record {k}",
                        el.count, el.name
                    ),
                )
            };
            for p in &el.properties {
                match p {
                    Property::Scalar(s, _) => {
                        let b = bytes.get(pos..pos + s.size()).ok_or_else(truncated)?;
                        rec.push(s.decode(b, little));
                        pos += s.size();
                    }
                    Property::List(c, item) => {
                        let b = bytes.get(pos..pos + c.size()).ok_or_else(truncated)?;
                        let len = c.decode(b, little);
                        if len < 0.0 {
                            return Err(Error::format(origin, pos as u64, "negative list length"));
                        }
                        pos += c.size();
                        let skip = (len as usize).saturating_mul(item.size());
                        if bytes.len() - pos < skip {
                            return Err(truncated());
                        }
                        pos += skip;
                        rec.push(f64::NAN);
                    }
                }
            }
            record(ei, &rec);
        }
    }
    Ok(())
}

/// Reads the ASCII records of `elements` from `text` (which starts after header line
/// `line_no`), calling `record(element index, values)`.
fn read_ascii(
    text: &str,
    line_no: usize,
    elements: &[Element],
    origin: &Path,
    record: &mut dyn FnMut(usize, &[f64]),
) -> Result<()> {
    let mut tokens = text
        .lines()
        .enumerate()
        .flat_map(|(i, l)| l.split_whitespace().map(move |t| (line_no + 1 + i, t)));
    let end_line = line_no + text.lines().count();
    let mut rec = Vec::new();
    for (ei, el) in elements.iter().enumerate() {
        for k in 0..el.count {
            rec.clear();
            let mut next = || {
                tokens.next().ok_or_else(|| {
                    Error::parse(
                        origin,
                        end_line.max(line_no),
                        format!(
                            "truncated: the header says {} {} records but the data ends in record {k}",
                            el.count, el.name
                        ),
                    )
                })
            };
            let mut number = |s: Scalar| -> Result<f64> {
                let (line, tok) = next()?;
                let v: f64 = tok
                    .parse()
                    .map_err(|_| Error::parse(origin, line, format!("{tok:?} is not a number")))?;
                if !s.is_float() && v.fract() != 0.0 {
                    return Err(Error::parse(
                        origin,
                        line,
                        format!("{tok:?} is not an integer"),
                    ));
                }
                Ok(v)
            };
            for p in &el.properties {
                match p {
                    Property::Scalar(s, _) => rec.push(number(*s)?),
                    Property::List(c, item) => {
                        let len = number(*c)?;
                        if len < 0.0 {
                            return Err(Error::parse(origin, line_no, "negative list length"));
                        }
                        for _ in 0..len as usize {
                            number(*item)?;
                        }
                        rec.push(f64::NAN);
                    }
                }
            }
            record(ei, &rec);
        }
    }
    Ok(())
}
