//! PLY point clouds: a binary little-endian writer (`x y z` float32, `red green blue` uchar)
//! and a reader for binary little-endian vertex data.
//!
//! Written header:
//! ```text
//! ply
//! format binary_little_endian 1.0
//! comment densa point cloud
//! element vertex N
//! property float x
//! property float y
//! property float z
//! property uchar red
//! property uchar green
//! property uchar blue
//! end_header
//! ```
//! followed by `N × 15` bytes. The reader accepts any scalar vertex properties (`char`,
//! `uchar`, `short`, `ushort`, `int`, `uint`, `float`, `double` and their `int8`… aliases),
//! needs `x y z`, takes `red green blue` when present (white otherwise) and ignores the rest;
//! elements after `vertex` are not read. Writes are atomic.

use super::DatasetError;
use std::path::Path;

/// Colour given to points read from a file without `red green blue`.
pub const DEFAULT_COLOR: [u8; 3] = [255, 255, 255];
/// Bytes per written vertex: three f32 and three u8.
pub const WRITTEN_VERTEX_BYTES: usize = 15;

/// A coloured point cloud.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PointCloud {
    /// Points (metres, in whatever frame the caller chose).
    pub points: Vec<[f32; 3]>,
    /// One RGB colour per point.
    pub colors: Vec<[u8; 3]>,
}

const HEADER_PREFIX: &str = "ply\nformat binary_little_endian 1.0\ncomment densa point cloud\n";
const VERTEX_PROPERTIES: &str = "property float x\nproperty float y\nproperty float z\n\
property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n";

/// Encodes a point cloud as binary little-endian PLY bytes.
pub fn encode_ply(cloud: &PointCloud) -> Result<Vec<u8>, String> {
    if cloud.points.len() != cloud.colors.len() {
        return Err(format!(
            "{} points but {} colours",
            cloud.points.len(),
            cloud.colors.len()
        ));
    }
    let mut out = Vec::with_capacity(256 + cloud.points.len() * WRITTEN_VERTEX_BYTES);
    out.extend_from_slice(HEADER_PREFIX.as_bytes());
    out.extend_from_slice(format!("element vertex {}\n", cloud.points.len()).as_bytes());
    out.extend_from_slice(VERTEX_PROPERTIES.as_bytes());
    for (p, c) in cloud.points.iter().zip(&cloud.colors) {
        for v in p {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.extend_from_slice(c);
    }
    Ok(out)
}

/// Writes a point cloud as binary little-endian PLY, atomically.
pub fn write_ply(path: &Path, cloud: &PointCloud) -> Result<(), DatasetError> {
    let bytes = encode_ply(cloud).map_err(|message| DatasetError::Parse {
        path: path.to_path_buf(),
        line: 0,
        message,
    })?;
    crate::fsutil::write_atomic(path, |w| w.write_all(&bytes)).map_err(|source| DatasetError::Io {
        path: path.to_path_buf(),
        source,
    })
}

#[derive(Clone, Copy, Debug, PartialEq)]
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
    fn parse(name: &str) -> Option<Self> {
        Some(match name {
            "char" | "int8" => Self::I8,
            "uchar" | "uint8" => Self::U8,
            "short" | "int16" => Self::I16,
            "ushort" | "uint16" => Self::U16,
            "int" | "int32" => Self::I32,
            "uint" | "uint32" => Self::U32,
            "float" | "float32" => Self::F32,
            "double" | "float64" => Self::F64,
            _ => return None,
        })
    }

    fn size(self) -> usize {
        match self {
            Self::I8 | Self::U8 => 1,
            Self::I16 | Self::U16 => 2,
            Self::I32 | Self::U32 | Self::F32 => 4,
            Self::F64 => 8,
        }
    }

    fn read(self, b: &[u8]) -> f64 {
        let arr = |n: usize| {
            let mut a = [0u8; 8];
            a[..n].copy_from_slice(&b[..n]);
            a
        };
        match self {
            Self::I8 => f64::from(b[0] as i8),
            Self::U8 => f64::from(b[0]),
            Self::I16 => f64::from(i16::from_le_bytes([b[0], b[1]])),
            Self::U16 => f64::from(u16::from_le_bytes([b[0], b[1]])),
            Self::I32 => f64::from(i32::from_le_bytes([b[0], b[1], b[2], b[3]])),
            Self::U32 => f64::from(u32::from_le_bytes([b[0], b[1], b[2], b[3]])),
            Self::F32 => f64::from(f32::from_le_bytes([b[0], b[1], b[2], b[3]])),
            Self::F64 => f64::from_le_bytes(arr(8)),
        }
    }
}

/// Reads a binary little-endian PLY point cloud (see the module docs).
pub fn read_ply(path: &Path) -> Result<PointCloud, DatasetError> {
    let bytes = crate::fsutil::read_regular(path).map_err(|source| DatasetError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    decode_ply(&bytes, path)
}

/// Decodes binary little-endian PLY bytes; `source` names the file in errors.
pub fn decode_ply(bytes: &[u8], source: &Path) -> Result<PointCloud, DatasetError> {
    let err = |line: usize, message: String| DatasetError::Parse {
        path: source.to_path_buf(),
        line,
        message,
    };
    let mut pos = 0usize;
    let mut line_no = 0usize;
    let mut vertex_count: Option<usize> = None;
    let mut in_vertex = false;
    let mut props: Vec<(String, Scalar)> = Vec::new();
    let mut saw_format = false;
    loop {
        let end = bytes[pos..]
            .iter()
            .position(|&b| b == b'\n')
            .ok_or_else(|| err(line_no + 1, "header ends before `end_header`".into()))?;
        let line = std::str::from_utf8(&bytes[pos..pos + end])
            .map_err(|_| err(line_no + 1, "header line is not UTF-8".into()))?
            .trim_end_matches('\r')
            .trim();
        pos += end + 1;
        line_no += 1;
        let tokens: Vec<&str> = line.split_whitespace().collect();
        match tokens.as_slice() {
            ["ply"] if line_no == 1 => {}
            _ if line_no == 1 => return Err(err(1, "expected the magic line `ply`".into())),
            ["format", "binary_little_endian", _] => saw_format = true,
            ["format", other, _] => {
                return Err(err(
                    line_no,
                    format!("format `{other}` is not supported (expected binary_little_endian)"),
                ));
            }
            ["comment", ..] | ["obj_info", ..] => {}
            ["element", name, count] => {
                if vertex_count.is_some() && in_vertex {
                    in_vertex = false;
                }
                if *name == "vertex" {
                    let n = count
                        .parse()
                        .map_err(|_| err(line_no, format!("bad vertex count `{count}`")))?;
                    vertex_count = Some(n);
                    in_vertex = true;
                } else if vertex_count.is_none() {
                    return Err(err(
                        line_no,
                        format!("element `{name}` before `vertex` is not supported"),
                    ));
                }
            }
            ["property", "list", ..] if in_vertex => {
                return Err(err(
                    line_no,
                    "list properties on vertices are not supported".into(),
                ));
            }
            ["property", ty, name] => {
                if in_vertex {
                    let s = Scalar::parse(ty)
                        .ok_or_else(|| err(line_no, format!("unknown property type `{ty}`")))?;
                    props.push(((*name).to_string(), s));
                }
            }
            ["property", ..] if !in_vertex => {}
            ["end_header"] => break,
            _ => return Err(err(line_no, format!("unexpected header line `{line}`"))),
        }
    }
    if !saw_format {
        return Err(err(line_no, "no `format` line".into()));
    }
    let n = vertex_count.ok_or_else(|| err(line_no, "no `element vertex` line".into()))?;
    let offset_of = |name: &str| {
        let mut off = 0;
        for (p, s) in &props {
            if p == name {
                return Some((off, *s));
            }
            off += s.size();
        }
        None
    };
    let stride: usize = props.iter().map(|(_, s)| s.size()).sum();
    let xyz = ["x", "y", "z"]
        .map(|c| offset_of(c).ok_or_else(|| err(line_no, format!("no vertex property `{c}`"))));
    let [x, y, z] = xyz;
    let (x, y, z) = (x?, y?, z?);
    let rgb = match (offset_of("red"), offset_of("green"), offset_of("blue")) {
        (Some(r), Some(g), Some(b)) => Some([r, g, b]),
        _ => None,
    };
    let body = &bytes[pos..];
    // A count the data cannot hold is refused before anything is sized by it (so a huge
    // count neither overflows nor allocates).
    if n.checked_mul(stride).is_none_or(|need| body.len() < need) {
        return Err(err(
            line_no,
            format!(
                "vertex data is truncated: {} bytes for {n} vertices of {stride} bytes",
                body.len()
            ),
        ));
    }
    let mut cloud = PointCloud {
        points: Vec::with_capacity(n),
        colors: Vec::with_capacity(n),
    };
    for rec in body.chunks_exact(stride.max(1)).take(n) {
        let get = |(off, s): (usize, Scalar)| s.read(&rec[off..]);
        cloud
            .points
            .push([get(x) as f32, get(y) as f32, get(z) as f32]);
        cloud.colors.push(match rgb {
            Some(c) => c.map(|ch| get(ch).clamp(0.0, 255.0) as u8),
            None => DEFAULT_COLOR,
        });
    }
    Ok(cloud)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header(count: &str) -> Vec<u8> {
        format!(
            "ply\nformat binary_little_endian 1.0\nelement vertex {count}\nproperty float x\n\
             property float y\nproperty float z\nend_header\n"
        )
        .into_bytes()
    }

    #[test]
    fn a_vertex_count_beyond_the_data_is_an_error_not_an_overflow() {
        for count in ["18446744073709551615", "1537228672809129302", "2"] {
            let mut bytes = header(count);
            bytes.extend_from_slice(&[0u8; 12]);
            let e = decode_ply(&bytes, Path::new("cloud.ply")).unwrap_err();
            let msg = e.to_string();
            assert!(
                msg.contains("cloud.ply") && msg.contains("truncated"),
                "{msg}"
            );
        }
        let mut bytes = header("1");
        bytes.extend_from_slice(&[0u8; 12]);
        let cloud = decode_ply(&bytes, Path::new("cloud.ply")).unwrap();
        assert_eq!(cloud.points, vec![[0.0; 3]]);
    }
}
