//! NumPy's `.npy` (one array) and `.npz` (a zip of `.npy` files) for float arrays, so that
//! predictions and ground truth move between this crate and Python unchanged.
//!
//! Reading accepts little-endian `float32` and `float64` (converted to `f32`) in C order, format
//! versions 1-3; writing produces version 1.0 `<f4`, which every NumPy reads.

use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use super::DataError;

/// A C-order float array.
#[derive(Clone, Debug, PartialEq)]
pub struct Array {
    /// Size of each dimension, outermost first.
    pub shape: Vec<usize>,
    /// The values, `shape.iter().product()` of them.
    pub data: Vec<f32>,
}

impl Array {
    /// An array of `shape` holding `data`; panics if their sizes differ.
    pub fn new(shape: Vec<usize>, data: Vec<f32>) -> Self {
        assert_eq!(
            shape.iter().product::<usize>(),
            data.len(),
            "shape {shape:?} does not match {} values",
            data.len()
        );
        Array { shape, data }
    }
}

const MAGIC: &[u8] = b"\x93NUMPY";

/// The bytes of a `.npy` file holding `array` as `<f4`.
pub fn encode(array: &Array) -> Vec<u8> {
    let shape = match array.shape.as_slice() {
        [n] => format!("({n},)"),
        dims => format!(
            "({})",
            dims.iter()
                .map(|d| d.to_string())
                .collect::<Vec<_>>()
                .join(", ")
        ),
    };
    let mut header = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': {shape}, }}");
    // Pad with spaces and a final newline so the data starts on a 64-byte boundary.
    let unpadded = MAGIC.len() + 2 + 2 + header.len() + 1;
    header.push_str(&" ".repeat((64 - unpadded % 64) % 64));
    header.push('\n');
    let mut out = Vec::with_capacity(MAGIC.len() + 4 + header.len() + array.data.len() * 4);
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&[1, 0]);
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for v in &array.data {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out
}

/// Parses `.npy` bytes; `path` only names the file in errors.
pub fn decode(bytes: &[u8], path: &Path) -> Result<Array, DataError> {
    let bad = |message: String| DataError::format(path, format!("not a float .npy: {message}"));
    if bytes.len() < 10 || &bytes[..6] != MAGIC {
        return Err(bad("missing the \\x93NUMPY magic".into()));
    }
    let (header_len, header_start) = match bytes[6] {
        1 => (usize::from(u16::from_le_bytes([bytes[8], bytes[9]])), 10),
        2 | 3 if bytes.len() >= 12 => (
            u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
            12,
        ),
        v => return Err(bad(format!("unsupported format version {v}"))),
    };
    let data_start = header_start + header_len;
    let header = bytes
        .get(header_start..data_start)
        .and_then(|h| std::str::from_utf8(h).ok())
        .ok_or_else(|| bad("truncated header".into()))?;
    let descr = header_value(header, "descr")
        .map(|v| v.trim_matches(|c| c == '\'' || c == '"'))
        .ok_or_else(|| bad(format!("no 'descr' in header `{}`", header.trim())))?;
    if header_value(header, "fortran_order") != Some("False") {
        return Err(bad("only C-order arrays are supported".into()));
    }
    let shape_text = header_value(header, "shape")
        .ok_or_else(|| bad(format!("no 'shape' in header `{}`", header.trim())))?;
    let shape = shape_text
        .trim_matches(|c| c == '(' || c == ')')
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.parse::<usize>())
        .collect::<Result<Vec<_>, _>>()
        .map_err(|_| bad(format!("bad shape `{shape_text}`")))?;
    let count: usize = shape.iter().product();
    let payload = &bytes[data_start.min(bytes.len())..];
    let element = match descr {
        "<f4" => 4,
        "<f8" => 8,
        "|O" => {
            return Err(DataError::PickledArray {
                path: path.to_path_buf(),
            });
        }
        other => return Err(bad(format!("dtype `{other}` (expected '<f4' or '<f8')"))),
    };
    if payload.len() != count * element {
        return Err(bad(format!(
            "shape {shape:?} needs {} bytes of data, the file has {}",
            count * element,
            payload.len()
        )));
    }
    let data = if element == 4 {
        payload
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect()
    } else {
        payload
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().expect("8-byte chunk")) as f32)
            .collect()
    };
    Ok(Array { shape, data })
}

/// The text after `'key':` in a header dict, up to the next top-level comma.
fn header_value<'a>(header: &'a str, key: &str) -> Option<&'a str> {
    let start = header.find(&format!("'{key}'"))? + key.len() + 2;
    let rest = header[start..].trim_start().strip_prefix(':')?.trim_start();
    let end = if rest.starts_with('(') {
        rest.find(')')? + 1
    } else {
        rest.find([',', '}'])?
    };
    Some(rest[..end].trim())
}

/// Reads one `.npy` file.
pub fn read_npy(path: &Path) -> Result<Array, DataError> {
    decode(&super::read_file(path)?, path)
}

/// Writes `array` as a version 1.0 `<f4` `.npy` file, creating its directory.
pub fn write_npy(path: &Path, array: &Array) -> Result<(), DataError> {
    super::write_file(path, &encode(array))
}

/// Writes named arrays as a deflate-compressed `.npz` (what `np.savez_compressed` writes);
/// `np.load(path)[name]` reads each back.
pub fn write_npz<'a>(
    path: &Path,
    arrays: impl IntoIterator<Item = (String, &'a Array)>,
) -> Result<(), DataError> {
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent).map_err(|e| DataError::io(parent, e))?;
    }
    let file = std::fs::File::create(path).map_err(|e| DataError::io(path, e))?;
    let zip_error = |e: zip::result::ZipError| DataError::format(path, e.to_string());
    let mut zip = zip::ZipWriter::new(std::io::BufWriter::new(file));
    let options = zip::write::SimpleFileOptions::default()
        .compression_method(zip::CompressionMethod::Deflated)
        .large_file(true);
    for (name, array) in arrays {
        zip.start_file(format!("{name}.npy"), options)
            .map_err(zip_error)?;
        zip.write_all(&encode(array))
            .map_err(|e| DataError::io(path, e))?;
    }
    zip.finish()
        .map_err(zip_error)?
        .flush()
        .map_err(|e| DataError::io(path, e))
}

/// An open `.npz` whose arrays are read one at a time, by position or name: a file of
/// thousands of ground-truth maps is never all in memory.
pub struct NpzReader {
    path: PathBuf,
    zip: zip::ZipArchive<std::io::BufReader<std::fs::File>>,
}

impl NpzReader {
    /// Opens `path` and reads its directory.
    pub fn open(path: &Path) -> Result<Self, DataError> {
        let file = std::fs::File::open(path).map_err(|e| DataError::io(path, e))?;
        let zip = zip::ZipArchive::new(std::io::BufReader::new(file))
            .map_err(|e| DataError::format(path, format!("not an .npz: {e}")))?;
        Ok(NpzReader {
            path: path.to_path_buf(),
            zip,
        })
    }

    /// Number of arrays.
    pub fn len(&self) -> usize {
        self.zip.len()
    }

    /// Whether the archive holds no array.
    pub fn is_empty(&self) -> bool {
        self.zip.is_empty()
    }

    /// The `index`-th array in archive order, with its name stripped of `.npy`.
    pub fn by_index(&mut self, index: usize) -> Result<(String, Array), DataError> {
        let path = &self.path;
        let zip_error =
            |e: zip::result::ZipError| DataError::format(path, format!("not an .npz: {e}"));
        let mut entry = self.zip.by_index(index).map_err(zip_error)?;
        let name = entry.name().trim_end_matches(".npy").to_string();
        let mut bytes = Vec::with_capacity(entry.size() as usize);
        entry
            .read_to_end(&mut bytes)
            .map_err(|e| DataError::io(path, e))?;
        let array = decode(&bytes, path).map_err(|e| match e {
            // The whole file is then of that kind: said of the file, not of an entry.
            pickled @ DataError::PickledArray { .. } => pickled,
            e => DataError::format(path, format!("entry `{name}`: {e}")),
        })?;
        Ok((name, array))
    }
}

/// Reads every array of an `.npz`, in archive order, with names stripped of `.npy`.
pub fn read_npz(path: &Path) -> Result<Vec<(String, Array)>, DataError> {
    let mut npz = NpzReader::open(path)?;
    (0..npz.len()).map(|i| npz.by_index(i)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_object_array_is_refused_as_a_pickle() {
        let header = b"{'descr': '|O', 'fortran_order': False, 'shape': (2,), }\n";
        let npy = [
            MAGIC,
            b"\x01\x00",
            &(header.len() as u16).to_le_bytes(),
            header,
        ]
        .concat();
        let err = decode(&npy, Path::new("gt.npy")).unwrap_err();
        assert!(matches!(err, DataError::PickledArray { .. }), "{err}");
    }

    #[test]
    fn npy_round_trip_and_alignment() {
        for shape in [vec![5], vec![2, 3], vec![2, 1, 2]] {
            let n = shape.iter().product();
            let array = Array::new(shape, (0..n).map(|i| i as f32 * 0.5 - 1.0).collect());
            let bytes = encode(&array);
            let header_len = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
            assert_eq!((10 + header_len) % 64, 0);
            assert_eq!(decode(&bytes, Path::new("a.npy")).unwrap(), array);
        }
    }

    #[test]
    fn rejects_wrong_dtype_and_truncation() {
        let array = Array::new(vec![2, 2], vec![1.0; 4]);
        let mut bytes = encode(&array);
        bytes.truncate(bytes.len() - 1);
        let err = decode(&bytes, Path::new("p.npy")).unwrap_err().to_string();
        assert!(err.contains("p.npy") && err.contains("16 bytes"), "{err}");
        let mut bytes = encode(&array);
        let at = bytes.windows(3).position(|w| w == b"<f4").unwrap();
        bytes[at + 1] = b'i';
        let err = decode(&bytes, Path::new("q.npy")).unwrap_err().to_string();
        assert!(err.contains("q.npy") && err.contains("<i4"), "{err}");
    }
}
