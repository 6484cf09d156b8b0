//! `monodist predict --image-path`: a depth picture of each image, as Monodepth2's
//! `test_simple.py` makes them, at the image's own resolution.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use indicatif::ProgressBar;

use crate::inference::{InferenceArgs, load_checkpoint};
use crate::progress_bar;
use data::image_io::{ImageFormat, write_rgb};
use data::npy::{Array, write_npy};
use eval::colormap::{magma, red_blue};
use eval::picture::Picture;
use eval::predict::Checkpoint;
use model::backend::{BackendTask, run_on};

/// Extensions read from a folder, in any case.
const EXTENSIONS: [&str; 3] = ["jpg", "jpeg", "png"];
/// What each picture's files are named after its stem; folder listings skip the pictures, so
/// that writing into the images' own folder (the default) and running again reads no output.
const PICTURE_SUFFIX: &str = "_disp.png";
/// The offsets' picture, with --save-offsets.
const OFFSETS_SUFFIX: &str = "_offsets.png";

/// What `predict --image-path` was asked to do.
pub struct PictureJob<'a> {
    pub weights: &'a Path,
    pub image_path: &'a Path,
    pub out: Option<&'a Path>,
    pub save_depth: bool,
    pub save_offsets: bool,
    pub inference: &'a InferenceArgs,
}

/// Which files beside `<stem>_disp.png` and `<stem>_disp.npy` each picture gets.
#[derive(Clone, Copy)]
struct Extras {
    depth: bool,
    offsets: bool,
}

/// Predicts every image and writes its files; unreadable images are reported on stderr as they
/// come, skipped, and make the command fail once the others are written.
pub fn predict_pictures(job: PictureJob) -> Result<()> {
    let (images, folder) = find_images(job.image_path)?;
    check_unique_stems(&images)?;
    let out = job.out.map_or(folder, Path::to_path_buf);
    let checkpoint = load_checkpoint(job.weights, job.inference)?;
    if job.save_offsets && !checkpoint.trained.model.refines_offsets() {
        bail!(
            "--save-offsets: this depth network has no offset refinement (it was trained \
             without --offset-refinement), so it predicts no offsets"
        );
    }
    println!(
        "-> Predicting {} image(s) at {}x{} on {}",
        images.len(),
        checkpoint.trained.width,
        checkpoint.trained.height,
        job.inference.backend
    );
    let task = Pictures {
        checkpoint,
        show_progress: job.image_path.is_dir(),
        images: &images,
        out: &out,
        extras: Extras {
            depth: job.save_depth,
            offsets: job.save_offsets,
        },
        inference: job.inference,
    };
    let failed = run_on(job.inference.backend, job.inference.device, task)??;
    let written = images.len() - failed.len();
    println!("-> Wrote {written} depth picture(s) to {}", out.display());
    if !failed.is_empty() {
        let names: Vec<String> = failed.iter().map(|p| p.display().to_string()).collect();
        bail!(
            "{} of {} images could not be read: {}",
            failed.len(),
            images.len(),
            names.join(", ")
        );
    }
    Ok(())
}

/// The images to predict, in name order, and the folder holding them (where test_simple.py
/// writes its outputs).
fn find_images(path: &Path) -> Result<(Vec<PathBuf>, PathBuf)> {
    if !path.is_dir() {
        if !path.exists() {
            bail!("--image-path {}: no such file or folder", path.display());
        }
        let folder = path.parent().filter(|p| !p.as_os_str().is_empty());
        return Ok((
            vec![path.to_path_buf()],
            folder.unwrap_or(Path::new(".")).into(),
        ));
    }
    let listing = std::fs::read_dir(path).with_context(|| format!("listing {}", path.display()))?;
    let mut images = Vec::new();
    for entry in listing {
        let file = entry
            .with_context(|| format!("listing {}", path.display()))?
            .path();
        if file.is_file() && is_image_name(&file) {
            images.push(file);
        }
    }
    if images.is_empty() {
        bail!(
            "{} holds no images: looked for files ending in .{} (any case)",
            path.display(),
            EXTENSIONS.join(", .")
        );
    }
    images.sort();
    Ok((images, path.to_path_buf()))
}

/// An accepted extension, and not one of this command's own pictures.
fn is_image_name(file: &Path) -> bool {
    let name = file.file_name().unwrap_or_default().to_string_lossy();
    let ext = file.extension().unwrap_or_default().to_string_lossy();
    let output = [PICTURE_SUFFIX, OFFSETS_SUFFIX]
        .iter()
        .any(|suffix| name.ends_with(suffix));
    EXTENSIONS.iter().any(|e| ext.eq_ignore_ascii_case(e)) && !output
}

fn stem(path: &Path) -> String {
    path.file_stem()
        .unwrap_or_default()
        .to_string_lossy()
        .into_owned()
}

/// `a.jpg` and `a.png` would overwrite each other's outputs: refuse before predicting.
fn check_unique_stems(images: &[PathBuf]) -> Result<()> {
    let mut seen: HashMap<String, &Path> = HashMap::new();
    for image in images {
        if let Some(other) = seen.insert(stem(image), image) {
            bail!(
                "{} and {} would both write {}{PICTURE_SUFFIX}: rename one",
                other.display(),
                image.display(),
                stem(image)
            );
        }
    }
    Ok(())
}

/// Writes `<stem>_disp.png`, `<stem>_disp.npy` and, as `extras` asks, `<stem>_depth.npy` and
/// `<stem>_offsets.npy` and `.png`.
fn write_picture(out: &Path, image: &Path, picture: &Picture, extras: Extras) -> Result<()> {
    let disp = &picture.disp;
    let &[height, width] = &disp.shape[..] else {
        unreachable!("a picture's disparity is H x W");
    };
    let stem = stem(image);
    write_rgb(
        &out.join(format!("{stem}{PICTURE_SUFFIX}")),
        &magma(&disp.data, height, width),
        ImageFormat::Png,
    )?;
    write_npy(&out.join(format!("{stem}_disp.npy")), disp)?;
    if extras.depth {
        let depth = disp.data.iter().map(|d| 1.0 / d).collect();
        write_npy(
            &out.join(format!("{stem}_depth.npy")),
            &Array::new(disp.shape.clone(), depth),
        )?;
    }
    if extras.offsets {
        let offsets = picture
            .offsets
            .as_ref()
            .expect("offsets were asked of a network that refines");
        let &[_, height, width] = &offsets.shape[..] else {
            unreachable!("offsets are 2 x H x W");
        };
        write_npy(&out.join(format!("{stem}_offsets.npy")), offsets)?;
        // x above y: the two planes are already stacked in that order.
        write_rgb(
            &out.join(format!("{stem}{OFFSETS_SUFFIX}")),
            &red_blue(&offsets.data, 2 * height, width),
            ImageFormat::Png,
        )?;
    }
    Ok(())
}

/// The images through the network in batches of --batch-size; returns those that could not
/// be read.
struct Pictures<'a> {
    checkpoint: Checkpoint,
    show_progress: bool,
    images: &'a [PathBuf],
    out: &'a Path,
    extras: Extras,
    inference: &'a InferenceArgs,
}

impl BackendTask for Pictures<'_> {
    type Output = Result<Vec<PathBuf>>;

    // Inference needs no autodiff: the inner backend runs it.
    fn run<B: burn::tensor::backend::AutodiffBackend>(self, device: B::Device) -> Self::Output {
        let trained = self.checkpoint.trained.clone();
        let net = self.checkpoint.depth_net::<B::InnerBackend>(&device)?;
        let bar = match self.show_progress {
            true => progress_bar(self.images.len(), "pictures"),
            false => ProgressBar::hidden(),
        };
        let mut failed = Vec::new();
        for chunk in self.images.chunks(self.inference.batch_size.max(1)) {
            let results = eval::picture::predict_pictures(
                &net,
                &device,
                chunk,
                (trained.height, trained.width),
                trained.depth_range,
                self.inference.post_process,
                self.extras.offsets,
            )?;
            for (image, result) in chunk.iter().zip(results) {
                match result {
                    Ok(picture) => write_picture(self.out, image, &picture, self.extras)?,
                    Err(e) => {
                        let name = image.file_name().unwrap_or_default().to_string_lossy();
                        bar.suspend(|| eprintln!("-> Skipped {name}: {e}"));
                        failed.push(image.clone());
                    }
                }
                bar.inc(1);
            }
        }
        bar.finish_and_clear();
        Ok(failed)
    }
}
