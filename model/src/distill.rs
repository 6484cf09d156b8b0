//! Self-reference distillation: the masked depth L1 between the frozen teacher and the student.

use burn::tensor::Tensor;
use burn::tensor::backend::Backend;
use config::DistillMean;

/// The mean over scales of the masked L1 `M |D_teacher - D_student|`, depths at full
/// resolution, one per scale; `masks` holds one mask for every scale or one per scale. Each
/// scale's L1 is averaged over the pixels its mask keeps, or over all of them (masked ones
/// counting as zeros).
pub fn distillation_loss<B: Backend>(
    teacher_depths: &[Tensor<B, 4>],
    student_depths: &[Tensor<B, 4>],
    masks: &[Tensor<B, 4>],
    mean: DistillMean,
) -> Tensor<B, 1> {
    assert!(
        masks.len() == 1 || masks.len() == teacher_depths.len(),
        "{} masks for {} scales",
        masks.len(),
        teacher_depths.len()
    );
    let per_scale: Vec<_> = teacher_depths
        .iter()
        .zip(student_depths)
        .zip(masks.iter().cycle())
        .map(|((t, s), mask)| {
            let masked = (t.clone() - s.clone()).abs() * mask.clone();
            match mean {
                DistillMean::Kept => masked.sum() / mask.clone().sum().clamp_min(1.0),
                DistillMean::All => masked.mean(),
            }
        })
        .collect();
    let n = per_scale.len() as f64;
    Tensor::cat(per_scale, 0).sum() / n
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend::Cpu;

    /// Two scales of four pixels: each mean by hand.
    #[test]
    fn each_mean_divides_by_its_own_count() {
        let device = Default::default();
        let map = |v: [f32; 4]| Tensor::<Cpu, 1>::from_floats(v, &device).reshape([1, 1, 2, 2]);
        let teacher = [map([1.0, 2.0, 3.0, 4.0]), map([2.0, 2.0, 2.0, 2.0])];
        let student = [map([2.0, 2.0, 1.0, 4.0]), map([1.0, 1.0, 1.0, 1.0])];
        let masks = [map([1.0, 1.0, 1.0, 0.0]), map([1.0, 0.0, 0.0, 0.0])];
        let loss = |masks: &[Tensor<Cpu, 4>], mean| -> f32 {
            distillation_loss(&teacher, &student, masks, mean).into_scalar()
        };
        // Scale 0's kept errors 1, 0, 2; scale 1's 1.
        assert_eq!(
            loss(&masks, DistillMean::Kept),
            (3.0 / 3.0 + 1.0 / 1.0) / 2.0
        );
        assert_eq!(
            loss(&masks, DistillMean::All),
            (3.0 / 4.0 + 1.0 / 4.0) / 2.0
        );
        // One mask serves both scales: scale 1 keeps three errors of 1.
        assert_eq!(loss(&masks[..1], DistillMean::Kept), (1.0 + 1.0) / 2.0);
    }
}
