//! The KITTI raw layout and Monodepth2's split files.
//!
//! Layout: `<root>/<date>/<date>_drive_XXXX_sync/image_02|image_03/data/%010d.jpg|png`, with the
//! calibration of a whole day in `<root>/<date>/calib_cam_to_cam.txt`. A split file lists one
//! sample a line as `<date>/<drive> <frame> <l|r>` (left = `image_02`, right = `image_03`).

use std::fmt;
use std::path::{Path, PathBuf};

use super::DataError;

/// Which camera of the stereo rig a split line refers to.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Side {
    /// `l`: the left colour camera, `image_02`.
    Left,
    /// `r`: the right colour camera, `image_03`.
    Right,
}

impl Side {
    /// KITTI's camera number (2 or 3), as in `P_rect_02`.
    pub fn camera(self) -> u8 {
        match self {
            Side::Left => 2,
            Side::Right => 3,
        }
    }

    /// The image directory of this camera in a drive folder.
    pub fn image_dir(self) -> &'static str {
        match self {
            Side::Left => "image_02",
            Side::Right => "image_03",
        }
    }

    /// The letter a split line names this camera by.
    pub fn letter(self) -> char {
        match self {
            Side::Left => 'l',
            Side::Right => 'r',
        }
    }
}

/// One line of a split file.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SplitEntry {
    /// `<date>/<drive>`, e.g. `2011_09_26/2011_09_26_drive_0002_sync`.
    pub folder: String,
    /// Frame index within the drive (the file name's number).
    pub frame: u32,
    /// The camera.
    pub side: Side,
    /// 1-based line number in the split file, for error messages.
    pub line: usize,
}

impl SplitEntry {
    /// The recording day, whose directory holds the calibration files.
    pub fn date(&self) -> &str {
        self.folder.split('/').next().unwrap_or(&self.folder)
    }
}

impl fmt::Display for SplitEntry {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} {} {}", self.folder, self.frame, self.side.letter())
    }
}

/// Reads a split file; blank lines are ignored, anything else must be a sample line.
pub fn read_split(path: &Path) -> Result<Vec<SplitEntry>, DataError> {
    let text = std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
    parse_split(&text, path)
}

/// Parses split-file text; `path` only names the file in errors.
pub fn parse_split(text: &str, path: &Path) -> Result<Vec<SplitEntry>, DataError> {
    let mut entries = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line_no = i + 1;
        if line.trim().is_empty() {
            continue;
        }
        let bad = |message: String| DataError::SplitLine {
            path: path.to_path_buf(),
            line: line_no,
            message,
        };
        let fields: Vec<&str> = line.split_whitespace().collect();
        let [folder, frame, side] = fields[..] else {
            return Err(bad(format!(
                "expected `<date>/<drive> <frame> <l|r>`, found `{}`",
                line.trim()
            )));
        };
        if !folder.contains('/') {
            return Err(bad(format!(
                "expected the folder as `<date>/<drive>`, found `{folder}`"
            )));
        }
        let frame = frame
            .parse::<u32>()
            .map_err(|_| bad(format!("expected a frame number, found `{frame}`")))?;
        let side = match side {
            "l" => Side::Left,
            "r" => Side::Right,
            _ => return Err(bad(format!("expected side `l` or `r`, found `{side}`"))),
        };
        entries.push(SplitEntry {
            folder: folder.to_string(),
            frame,
            side,
            line: line_no,
        });
    }
    Ok(entries)
}

/// Writes entries in Monodepth2's format, one a line.
pub fn write_split(path: &Path, entries: &[SplitEntry]) -> Result<(), DataError> {
    let text: String = entries.iter().map(|e| format!("{e}\n")).collect();
    super::write_file(path, text.as_bytes())
}

/// Paths inside a KITTI raw root.
#[derive(Clone, Debug)]
pub struct KittiRaw {
    /// The directory holding the `<date>` directories.
    pub root: PathBuf,
}

/// Image file extensions accepted, in order of preference: Monodepth2 converts KITTI's PNGs to
/// JPEG; the raw download has PNG.
const IMAGE_EXTENSIONS: [&str; 2] = ["jpg", "png"];

impl KittiRaw {
    /// The layout under `root`.
    pub fn new(root: impl Into<PathBuf>) -> Self {
        KittiRaw { root: root.into() }
    }

    /// The image of `frame` (any extension), without checking that it exists.
    fn image_stem(&self, folder: &str, frame: i64, side: Side) -> PathBuf {
        self.root
            .join(folder)
            .join(side.image_dir())
            .join("data")
            .join(format!("{frame:010}"))
    }

    /// The existing image file of `frame`, `.jpg` or `.png`.
    pub fn find_image(&self, folder: &str, frame: i64, side: Side) -> Option<PathBuf> {
        let stem = self.image_stem(folder, frame, side);
        IMAGE_EXTENSIONS
            .iter()
            .map(|ext| stem.with_extension(ext))
            .find(|p| p.is_file())
    }

    /// Where an image is written (by `synth`), with the given extension.
    pub fn image_path(&self, folder: &str, frame: u32, side: Side, ext: &str) -> PathBuf {
        self.image_stem(folder, frame.into(), side)
            .with_extension(ext)
    }

    /// `<root>/<date>`: the directory of the day's calibration files.
    pub fn calib_dir(&self, entry: &SplitEntry) -> PathBuf {
        self.root.join(entry.date())
    }

    /// The velodyne scan of `frame`: `<drive>/velodyne_points/data/%010d.bin`.
    pub fn velodyne_path(&self, folder: &str, frame: u32) -> PathBuf {
        self.root
            .join(folder)
            .join("velodyne_points")
            .join("data")
            .join(format!("{frame:010}.bin"))
    }

    /// KITTI's improved ("annotated") depth map of a frame, as Monodepth2's eigen_benchmark
    /// export reads it: `<drive>/proj_depth/groundtruth/image_0X/%010d.png`.
    pub fn improved_depth_path(&self, folder: &str, frame: u32, side: Side) -> PathBuf {
        self.root
            .join(folder)
            .join("proj_depth")
            .join("groundtruth")
            .join(side.image_dir())
            .join(format!("{frame:010}.png"))
    }
}

/// Temporal offsets of a training triplet, in the order of [`Triplet::frames`].
pub const TRIPLET_OFFSETS: [i64; 3] = [-1, 0, 1];

/// A training sample: frames -1, 0, +1 of one drive and camera.
#[derive(Clone, Debug)]
pub struct Triplet {
    /// The split line the triplet comes from; its frame is the centre one.
    pub entry: SplitEntry,
    /// Image files of frames -1, 0, +1.
    pub frames: [PathBuf; 3],
}

/// The triplets of a split whose frames all exist.
#[derive(Debug)]
pub struct ResolvedSplit {
    /// The samples, in split order.
    pub triplets: Vec<Triplet>,
    /// Lines dropped for missing frames (only with `skip_missing`).
    pub skipped_missing: usize,
}

/// Finds the three frames of every entry. A line with a missing frame is an error naming the
/// line and the first missing files, unless `skip_missing`, which drops and counts it.
pub fn resolve_triplets(
    raw: &KittiRaw,
    split_path: &Path,
    entries: &[SplitEntry],
    skip_missing: bool,
) -> Result<ResolvedSplit, DataError> {
    let mut triplets = Vec::with_capacity(entries.len());
    let mut skipped_missing = 0;
    for entry in entries {
        let found = TRIPLET_OFFSETS.map(|offset| {
            raw.find_image(&entry.folder, i64::from(entry.frame) + offset, entry.side)
        });
        if let [Some(prev), Some(cur), Some(next)] = found {
            triplets.push(Triplet {
                entry: entry.clone(),
                frames: [prev, cur, next],
            });
            continue;
        }
        if skip_missing {
            skipped_missing += 1;
            continue;
        }
        let missing = TRIPLET_OFFSETS
            .iter()
            .zip(&found)
            .filter(|(_, f)| f.is_none())
            .map(|(offset, _)| {
                raw.image_stem(&entry.folder, i64::from(entry.frame) + offset, entry.side)
                    .with_extension(IMAGE_EXTENSIONS[0])
            })
            .collect();
        return Err(DataError::MissingFrames {
            split: split_path.to_path_buf(),
            line: entry.line,
            sample: entry.to_string(),
            missing,
        });
    }
    Ok(ResolvedSplit {
        triplets,
        skipped_missing,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_monodepth2_lines() {
        let text = "2011_09_26/2011_09_26_drive_0022_sync 473 r\n\n2011_09_29/2011_09_29_drive_0026_sync 0000000001 l\n";
        let entries = parse_split(text, Path::new("s.txt")).unwrap();
        assert_eq!(entries.len(), 2);
        assert_eq!(entries[0].frame, 473);
        assert_eq!(entries[0].side, Side::Right);
        assert_eq!(entries[1].frame, 1);
        assert_eq!(entries[1].line, 3);
        assert_eq!(entries[1].date(), "2011_09_29");
        assert_eq!(
            entries[1].to_string(),
            "2011_09_29/2011_09_29_drive_0026_sync 1 l"
        );
    }

    #[test]
    fn malformed_line_names_file_and_line() {
        let text = "2011_09_26/d 1 l\n2011_09_26/d x l\n";
        let err = parse_split(text, Path::new("splits/a.txt"))
            .unwrap_err()
            .to_string();
        assert!(err.starts_with("splits/a.txt:2:"), "{err}");
        assert!(err.contains("frame number"), "{err}");
        let err = parse_split("2011_09_26/d 1 q", Path::new("b.txt"))
            .unwrap_err()
            .to_string();
        assert!(err.starts_with("b.txt:1:") && err.contains("`q`"), "{err}");
        let err = parse_split("2011_09_26/d 1", Path::new("c.txt"))
            .unwrap_err()
            .to_string();
        assert!(err.starts_with("c.txt:1:"), "{err}");
    }
}
