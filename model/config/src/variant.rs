//! Which step the method runs: the rule the paper writes, or the one its authors' code runs.
//!
//! The published numbers came from the SRD authors' `trainer_single_gpu.py`
//! (rnlee1998/SRD-Depth), which departs from the paper's text in several places. Each departure
//! is one field of [`StepRules`], and [`Variant::rules`] is the one place that says which
//! differences exist and what each variant does: the step reads the fields, never the variant.
//! Where a paper knob exists already (which sources and pose the multiview check uses, the
//! thresholds), the variant sets its value instead ([`crate::MethodConfig::set_variant`]).

use serde::{Deserialize, Serialize};

/// The training step a method configuration runs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "kebab-case")]
pub enum Variant {
    /// The rule the paper's text writes.
    #[default]
    Paper,
    /// The step the authors' code runs, which the paper's published numbers came from
    /// (`../shared/golden/SRD_STEP.md` lists each behaviour with its place in their code).
    Authors,
}

/// Which BatchNorm statistics the teacher's forward passes use.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TeacherNorm {
    /// Its running statistics: a frozen network in eval mode (the paper).
    Running,
    /// Each forward pass's own batch statistics: their teacher never leaves train mode, so
    /// the target and each source frame are normalised apart.
    Batch,
}

/// Which frames the teacher sees.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TeacherFrames {
    /// The un-jittered frames the losses compare.
    Plain,
    /// The colour-jittered frames the student sees.
    Jittered,
}

/// What the multiview check's hard test compares each error with.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CheckTest {
    /// Reprojection and geometric errors each below alpha and beta times their means over the
    /// pixels whose round trip stays inside the images (the paper's Eq. 11).
    BothErrorsOverValid,
    /// The geometric error alone below beta times its mean over every pixel, out-of-image
    /// ones included as their code counts them (`utils.py:202-205`).
    GeometricOverAll,
}

/// How the multiview check reads the source's depth at a reprojected point.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DepthSampling {
    /// Exact bilinear interpolation, the image's border outside it.
    Bilinear,
    /// `cv2.remap` with `INTER_LINEAR` and `BORDER_CONSTANT` 0 as the OpenCV they pin (4.5.5)
    /// computes it: positions snapped to 1/32 pixel, neighbours outside the image read 0.
    Remap32,
}

/// Over which pixels the distillation's masked L1 is averaged.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DistillMean {
    /// Those the mask keeps: `sum(M |D_t - D_s|) / sum(M)`.
    Kept,
    /// Every pixel, masked ones as zeros: `mean(M |D_t - D_s|)`.
    All,
}

/// Every place the two variants' steps differ, as switches the step reads.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct StepRules {
    /// The teacher's BatchNorm statistics.
    pub teacher_norm: TeacherNorm,
    /// The frames the teacher sees.
    pub teacher_frames: TeacherFrames,
    /// One multiview check and mask per loss scale, each on the teacher's depths at that scale;
    /// else one, at scale 0, for every scale.
    pub mask_per_scale: bool,
    /// The multiview check's hard test.
    pub check_test: CheckTest,
    /// How the check samples the source depth.
    pub depth_sampling: DepthSampling,
    /// The distillation's mean.
    pub distill_mean: DistillMean,
    /// The photometric warp's `grid_sample` takes pixel centres at the corners
    /// (`align_corners=True`); else at half-pixel offsets, as Monodepth2 under PyTorch >= 1.3.
    pub warp_align_corners: bool,
    /// The check's source depth at each scale comes from a teacher forward of its own, as
    /// their scale loop repeats it (`trainer_single_gpu.py:611-619`): the same numbers without
    /// drop path, so the step repeats it only with drop path on.
    pub source_forward_per_scale: bool,
    /// Tie-break noise drawn anew for every scale (Monodepth2 and the authors); else one draw
    /// serves every scale, a quarter of the loader's cost.
    pub noise_per_scale: bool,
}

impl Variant {
    /// What the step does under this variant.
    pub fn rules(self) -> StepRules {
        match self {
            Variant::Paper => StepRules {
                teacher_norm: TeacherNorm::Running,
                teacher_frames: TeacherFrames::Plain,
                mask_per_scale: false,
                check_test: CheckTest::BothErrorsOverValid,
                depth_sampling: DepthSampling::Bilinear,
                distill_mean: DistillMean::Kept,
                warp_align_corners: false,
                source_forward_per_scale: false,
                noise_per_scale: false,
            },
            // SRD_STEP.md's items 1, 4, 12, 14, 16, 18, 9, 4 and 11, in that order.
            Variant::Authors => StepRules {
                teacher_norm: TeacherNorm::Batch,
                teacher_frames: TeacherFrames::Jittered,
                mask_per_scale: true,
                check_test: CheckTest::GeometricOverAll,
                depth_sampling: DepthSampling::Remap32,
                distill_mean: DistillMean::All,
                warp_align_corners: true,
                source_forward_per_scale: true,
                noise_per_scale: true,
            },
        }
    }
}
