//! Self-reference distillation: the masked depth L1 between the frozen teacher and the student.

use burn::tensor::Tensor;
use burn::tensor::backend::Backend;

/// `mean over scales of sum(M |D_teacher - D_student|) / max(sum(M), 1)`, masked over the
/// whole batch; depths at full resolution, one per scale.
pub fn distillation_loss<B: Backend>(
    teacher_depths: &[Tensor<B, 4>],
    student_depths: &[Tensor<B, 4>],
    mask: Tensor<B, 4>,
) -> Tensor<B, 1> {
    let kept = mask.clone().sum().clamp_min(1.0);
    let per_scale: Vec<_> = teacher_depths
        .iter()
        .zip(student_depths)
        .map(|(t, s)| ((t.clone() - s.clone()).abs() * mask.clone()).sum() / kept.clone())
        .collect();
    let n = per_scale.len() as f64;
    Tensor::cat(per_scale, 0).sum() / n
}
