//! `monodist predict --image-path` as a researcher runs it on their own pictures: any size,
//! a folder with a broken file in it, depth pictures and `.npy` files at each image's size.

#[path = "../../data/tests/common/mod.rs"]
mod common;
mod run;

use std::path::{Path, PathBuf};

use burn::tensor::{Tensor, TensorData};
use common::scratch;
use config::{Decoder, Encoder, MonodepthConfig, TrainConfig};
use data::image_io::{ImageFormat, read_rgb, write_rgb};
use data::npy::read_npy;
use eval::disp_to_depth;
use eval::predict::{MAX_DEPTH, MIN_DEPTH, load_image};
use image::RgbImage;
use model::backend::Cpu;
use model::nets::Monodepth;
use model::resize::resize_bilinear;
use run::{monodist, s};

/// The network's input size, recorded in the checkpoint.
const NET: (usize, usize) = (64, 192);

/// A random-init network and a checkpoint folder holding it, as the coordinator writes one.
fn checkpoint(dir: &Path) -> (Monodepth<Cpu>, PathBuf) {
    let net = Monodepth::<Cpu>::init(&MonodepthConfig::default(), &Default::default());
    let folder = save_checkpoint(dir, &net, MonodepthConfig::default());
    (net, folder)
}

/// A checkpoint folder holding `net`, of architecture `model`, at the input size [`NET`].
fn save_checkpoint(dir: &Path, net: &Monodepth<Cpu>, model: MonodepthConfig) -> PathBuf {
    let folder = dir.join("epoch-0001");
    std::fs::create_dir_all(&folder).unwrap();
    model::weights::save_module(net, &folder.join("weights.safetensors")).unwrap();
    // Prediction reads only the architecture and input size; the data paths go unused.
    let mut config = TrainConfig::baseline("unused".into(), "unused.txt".into());
    (config.height, config.width) = NET;
    config.model = model;
    std::fs::write(
        folder.join("config.json"),
        serde_json::to_string(&config).unwrap(),
    )
    .unwrap();
    folder
}

/// A picture with structure in both directions, so the network's output varies.
fn picture(width: u32, height: u32) -> RgbImage {
    RgbImage::from_fn(width, height, |x, y| {
        let band = ((x / 7 + y / 5) % 2) as u8 * 90;
        image::Rgb([(x * 255 / width) as u8, (y * 255 / height) as u8, band])
    })
}

/// The dtype and shape in a `.npy` header, as NumPy wrote them.
fn npy_header(path: &Path) -> String {
    let bytes = std::fs::read(path).unwrap();
    let len = usize::from(u16::from_le_bytes([bytes[8], bytes[9]]));
    String::from_utf8(bytes[10..10 + len].to_vec()).unwrap()
}

/// What the library path gives for one image: the network's scaled disparity at its input
/// size, resized bilinearly (PyTorch's `align_corners=False`) to the image's size.
fn expected_disparity(net: &Monodepth<Cpu>, image: &Path) -> Vec<f32> {
    let (h, w) = NET;
    let (input, (height, width)) = load_image(image, h, w).unwrap();
    let device = Default::default();
    let images = Tensor::<Cpu, 4>::from_data(TensorData::new(input, [1, 3, h, w]), &device);
    let disp: Vec<f32> = net.depth.forward(images).disps[0]
        .clone()
        .into_data()
        .into_vec()
        .unwrap();
    let scaled: Vec<f32> = disp
        .iter()
        .map(|&d| disp_to_depth(d, MIN_DEPTH, MAX_DEPTH).0)
        .collect();
    let scaled = Tensor::<Cpu, 4>::from_data(TensorData::new(scaled, [1, 1, h, w]), &device);
    resize_bilinear(scaled, [height, width], false)
        .into_data()
        .into_vec()
        .unwrap()
}

#[test]
fn predicts_a_folder_of_pictures_and_names_the_broken_one() {
    let dir = scratch("pictures");
    let (net, weights) = checkpoint(&dir);
    let images = dir.join("images");
    // Two sizes, neither the network's, one of them odd; a JPEG and a PNG.
    let sizes = [
        ("street", 150, 100, ImageFormat::Png),
        ("room", 97, 61, ImageFormat::Jpeg),
    ];
    for (name, w, h, format) in sizes {
        let path = images.join(format!("{name}.{}", format.extension()));
        write_rgb(&path, &picture(w, h), format).unwrap();
    }
    std::fs::write(images.join("broken.png"), b"\x89PNG but nothing after").unwrap();
    std::fs::write(images.join("notes.txt"), b"not an image, not read").unwrap();
    let out = dir.join("out");

    let run = monodist(&[
        "predict",
        "--weights",
        &s(&weights),
        "--image-path",
        &s(&images),
        "--out",
        &s(&out),
        "--save-depth",
        "--batch-size",
        "2",
    ]);
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(!run.status.success(), "a broken image fails the run");
    assert!(stderr.contains("broken.png"), "{stderr}");
    assert!(stderr.contains("1 of 3 images"), "{stderr}");

    for (name, w, h, format) in sizes {
        let image = images.join(format!("{name}.{}", format.extension()));
        let picture = read_rgb(&out.join(format!("{name}_disp.png"))).unwrap();
        assert_eq!(picture.dimensions(), (w, h), "{name}: the input's size");
        let coloured = picture.pixels().filter(|p| p[0] != p[1] || p[1] != p[2]);
        assert!(
            coloured.count() > (w * h) as usize / 2,
            "{name}: magma, not grey"
        );
        let distinct: std::collections::HashSet<_> = picture.pixels().map(|p| p.0).collect();
        assert!(distinct.len() > 10, "{name}: {} colours", distinct.len());

        let disp_path = out.join(format!("{name}_disp.npy"));
        let header = npy_header(&disp_path);
        assert!(header.contains("'<f4'"), "{header}");
        assert!(header.contains(&format!("({h}, {w})")), "{header}");
        let disp = read_npy(&disp_path).unwrap();
        let expected = expected_disparity(&net, &image);
        assert_eq!(disp.data.len(), expected.len());
        for (i, (a, b)) in disp.data.iter().zip(&expected).enumerate() {
            assert!(
                (a - b).abs() <= 1e-5 * b.abs().max(1.0),
                "{name} pixel {i}: {a} vs {b}"
            );
        }

        let depth = read_npy(&out.join(format!("{name}_depth.npy"))).unwrap();
        assert_eq!(depth.shape, vec![h as usize, w as usize]);
        for (d, z) in disp.data.iter().zip(&depth.data) {
            assert!((d * z - 1.0).abs() < 1e-6, "depth is 1 / disparity");
        }
    }
    assert!(!out.join("broken_disp.png").exists());
    assert!(!out.join("notes_disp.png").exists());
}

#[test]
fn one_picture_goes_beside_itself() {
    let dir = scratch("picture-single");
    let (_, weights) = checkpoint(&dir);
    let image = dir.join("photo.jpg");
    write_rgb(&image, &picture(80, 50), ImageFormat::Jpeg).unwrap();
    let run = monodist(&[
        "predict",
        "--weights",
        &s(&weights),
        "--image-path",
        &s(&image),
    ]);
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    // As test_simple.py: next to the image, and only the disparity without --save-depth.
    assert_eq!(
        read_npy(&dir.join("photo_disp.npy")).unwrap().shape,
        vec![50, 80]
    );
    assert!(dir.join("photo_disp.png").exists());
    assert!(!dir.join("photo_depth.npy").exists());
    // Run again on the folder: the picture just written is not taken for an input.
    let again = monodist(&[
        "predict",
        "--weights",
        &s(&weights),
        "--image-path",
        &s(&dir),
    ]);
    assert!(
        again.status.success(),
        "{}",
        String::from_utf8_lossy(&again.stderr)
    );
    assert!(!dir.join("photo_disp_disp.png").exists());
}

#[test]
fn refuses_an_empty_folder_and_mixed_modes() {
    let dir = scratch("picture-refusals");
    let empty = dir.join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    std::fs::write(empty.join("readme.md"), b"no pictures here").unwrap();
    // The folder is refused before the weights are looked at.
    let run = monodist(&["predict", "--weights", "none", "--image-path", &s(&empty)]);
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(!run.status.success());
    assert!(stderr.contains(&s(&empty)), "{stderr}");
    assert!(
        stderr.contains(".jpg") && stderr.contains(".png"),
        "{stderr}"
    );

    let both = monodist(&[
        "predict",
        "--weights",
        "w",
        "--image-path",
        &s(&empty),
        "--split-file",
        "test_files.txt",
    ]);
    let stderr = String::from_utf8_lossy(&both.stderr);
    assert_eq!(both.status.code(), Some(2), "a usage error: {stderr}");
    assert!(stderr.contains("cannot be used with"), "{stderr}");
    let neither = monodist(&["predict", "--weights", "w"]);
    let stderr = String::from_utf8_lossy(&neither.stderr);
    assert_eq!(neither.status.code(), Some(2), "{stderr}");
    assert!(
        stderr.contains("--split-file") && stderr.contains("--image-path"),
        "{stderr}"
    );
}

#[test]
fn a_bare_weights_file_of_another_architecture_names_it_with_flags() {
    let dir = scratch("picture-bare-mpvit");
    // As the SRD authors' checkpoints: the HR decoder with offset refinement.
    let config = MonodepthConfig {
        encoder: Some(Encoder::MpvitTiny),
        decoder: Decoder::Hr,
        offset_refinement: true,
        ..MonodepthConfig::default()
    };
    let net = Monodepth::<Cpu>::init(&config, &Default::default());
    let weights = dir.join("mpvit_hr.safetensors");
    model::weights::save_module(&net, &weights).unwrap();
    let image = dir.join("photo.png");
    write_rgb(&image, &picture(70, 40), ImageFormat::Png).unwrap();
    let (w, s_w, i, s_i) = ("--weights", s(&weights), "--image-path", s(&image));
    let size = ["--height", "64", "--width", "192"];
    // Read as the default architecture, the file's keys do not fit: an error, not a guess.
    let wrong = monodist(&[&["predict", w, &s_w, i, &s_i][..], &size].concat());
    assert!(!wrong.status.success());
    let arch = ["--encoder", "mpvit-tiny", "--decoder", "hr"];
    let right = monodist(&[&["predict", w, &s_w, i, &s_i][..], &size, &arch].concat());
    assert!(
        right.status.success(),
        "{}",
        String::from_utf8_lossy(&right.stderr)
    );
    assert_eq!(
        read_npy(&dir.join("photo_disp.npy")).unwrap().shape,
        vec![40, 70]
    );
}

/// Monodepth2's decoder with offset refinement, its zero-initialised offset convolutions given
/// weights so that the offsets vary (about a pixel) as a trained network's do.
fn refining_net() -> (Monodepth<Cpu>, MonodepthConfig) {
    let config = MonodepthConfig {
        offset_refinement: true,
        ..MonodepthConfig::default()
    };
    let mut net = Monodepth::<Cpu>::init(&config, &Default::default());
    let mut tensors = model::weights::named_tensors(&net);
    for (name, data) in tensors.iter_mut() {
        if name.contains(".offset_heads.") && name.ends_with(".offset.conv.weight") {
            let values = (0..data.num_elements())
                .map(|i| (i as f32 * 0.7).sin())
                .collect();
            *data = TensorData::new(values, data.shape.clone());
        }
    }
    model::weights::apply_named(&mut net, tensors).unwrap();
    (net, config)
}

/// --save-offsets writes the decoder's full-resolution offsets as the library computes them,
/// at the network's size, and their red-blue picture (x above y).
#[test]
fn save_offsets_writes_the_decoders_offsets_and_their_picture() {
    let dir = scratch("picture-offsets");
    let (net, config) = refining_net();
    let weights = save_checkpoint(&dir, &net, config);
    let image = dir.join("photo.png");
    write_rgb(&image, &picture(150, 100), ImageFormat::Png).unwrap();
    let out = dir.join("out");
    let run = monodist(&[
        "predict",
        "--weights",
        &s(&weights),
        "--image-path",
        &s(&image),
        "--out",
        &s(&out),
        "--save-offsets",
    ]);
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );

    let (h, w) = NET;
    let path = out.join("photo_offsets.npy");
    let header = npy_header(&path);
    assert!(header.contains("'<f4'"), "{header}");
    assert!(header.contains(&format!("(2, {h}, {w})")), "{header}");
    let offsets = read_npy(&path).unwrap();
    let (input, _) = load_image(&image, h, w).unwrap();
    let images =
        Tensor::<Cpu, 4>::from_data(TensorData::new(input, [1, 3, h, w]), &Default::default());
    let expected: Vec<f32> = net.depth.forward(images).offsets[0]
        .clone()
        .into_data()
        .into_vec()
        .unwrap();
    let largest = expected.iter().fold(0f32, |m, v| m.max(v.abs()));
    assert!(largest > 0.1, "offsets of about a pixel, not {largest}");
    for (i, (a, b)) in offsets.data.iter().zip(&expected).enumerate() {
        assert!((a - b).abs() <= 1e-5 * largest, "offset {i}: {a} vs {b}");
    }

    let colours = read_rgb(&out.join("photo_offsets.png")).unwrap();
    assert_eq!(colours.dimensions(), (w as u32, 2 * h as u32), "x above y");
    let distinct: std::collections::HashSet<_> = colours.pixels().map(|p| p.0).collect();
    assert!(distinct.len() > 10, "{} colours", distinct.len());
    assert!(out.join("photo_disp.png").exists() && out.join("photo_disp.npy").exists());
    // Run again on the output folder: neither picture is taken for an input.
    let again = monodist(&[
        "predict",
        "--weights",
        &s(&weights),
        "--image-path",
        &s(&out),
    ]);
    let stderr = String::from_utf8_lossy(&again.stderr);
    assert!(!again.status.success(), "no inputs left: {stderr}");
    assert!(stderr.contains("holds no images"), "{stderr}");
}

/// Without offset refinement there are no offsets: refused before anything is predicted.
#[test]
fn save_offsets_is_refused_for_a_network_without_refinement() {
    let dir = scratch("picture-no-offsets");
    let (_, weights) = checkpoint(&dir);
    let image = dir.join("photo.png");
    write_rgb(&image, &picture(80, 50), ImageFormat::Png).unwrap();
    let args = [
        "predict",
        "--weights",
        &s(&weights),
        "--image-path",
        &s(&image),
    ];
    let run = monodist(&[&args[..], &["--save-offsets"]].concat());
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(!run.status.success());
    assert!(stderr.contains("--save-offsets"), "{stderr}");
    assert!(stderr.contains("no offset refinement"), "{stderr}");
    assert!(!dir.join("photo_disp.png").exists(), "nothing predicted");

    let split = monodist(&[
        "predict",
        "--weights",
        "w",
        "--split-file",
        "t.txt",
        "--save-offsets",
    ]);
    let stderr = String::from_utf8_lossy(&split.stderr);
    assert_eq!(split.status.code(), Some(2), "a usage error: {stderr}");
    assert!(stderr.contains("cannot be used with"), "{stderr}");
}
