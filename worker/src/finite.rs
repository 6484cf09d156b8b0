//! Whether a step's own result may go into the all-reduce: a loss or gradient that is not
//! finite must never be applied, and the run stops naming the rank and step where it arose.

use std::fmt;

use model::train::LossTerms;

/// The loss terms by the names `metrics.jsonl` gives them.
pub fn named(terms: &LossTerms) -> [(&'static str, f32); 5] {
    [
        ("total", terms.total),
        ("photometric", terms.photometric),
        ("smoothness", terms.smoothness),
        ("distillation", terms.distillation),
        ("mask_kept", terms.mask_kept),
    ]
}

/// What of a step's own result is not finite.
#[derive(Clone, Debug, PartialEq)]
pub enum NonFinite {
    /// The loss term of this name.
    Loss(&'static str),
    /// The gradient, first at this index where known.
    Gradient(Option<usize>),
}

impl NonFinite {
    /// The same fault with no index: for a check of the gradient's sum alone.
    pub fn without_index(self) -> Self {
        match self {
            NonFinite::Gradient(_) => NonFinite::Gradient(None),
            loss => loss,
        }
    }
}

impl fmt::Display for NonFinite {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            NonFinite::Loss(name) => write!(f, "the loss term `{name}` is not finite"),
            NonFinite::Gradient(None) => write!(f, "the gradient is not finite"),
            NonFinite::Gradient(Some(index)) => {
                write!(f, "the gradient is not finite (first at index {index})")
            }
        }
    }
}

/// The first part of a step's result that is not finite: its loss terms, then its gradient.
pub fn check(terms: &LossTerms, gradient: &[f32]) -> Result<(), NonFinite> {
    if let Some((name, _)) = named(terms).into_iter().find(|(_, v)| !v.is_finite()) {
        return Err(NonFinite::Loss(name));
    }
    match gradient.iter().position(|v| !v.is_finite()) {
        Some(index) => Err(NonFinite::Gradient(Some(index))),
        None => Ok(()),
    }
}

/// The first value of a safetensors blob's f32 tensors that is not finite, as (tensor name,
/// index): weights that must not be uploaded as a checkpoint.
pub fn first_non_finite(
    blob: &[u8],
) -> Result<Option<(String, usize)>, safetensors::SafeTensorError> {
    let tensors = safetensors::SafeTensors::deserialize(blob)?;
    let mut found = tensors
        .tensors()
        .into_iter()
        .filter(|(_, view)| view.dtype() == safetensors::Dtype::F32)
        .filter_map(|(name, view)| {
            let values = view.data().chunks_exact(4);
            let bytes = |b: &[u8]| [b[0], b[1], b[2], b[3]];
            let bad = values
                .map(|b| f32::from_le_bytes(bytes(b)))
                .position(|v| !v.is_finite());
            bad.map(|index| (name, index))
        })
        .collect::<Vec<_>>();
    // The tensors come in no fixed order: name the first by name, as a person would look.
    found.sort();
    Ok(found.into_iter().next())
}

/// Makes `gradient` carry a failed [`check`] into the all-reduce: every rank's mean is then
/// not finite, so every rank refuses the step alike, even when only a loss term was at fault.
pub fn poison(gradient: &mut [f32]) {
    if let Some(first) = gradient.first_mut() {
        *first = f32::NAN;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_step_is_refused_for_its_first_non_finite_loss_term_or_gradient_value() {
        let fine = LossTerms {
            total: 1.0,
            ..LossTerms::default()
        };
        assert_eq!(check(&fine, &[0.5, -2.0]), Ok(()));
        let nan_loss = LossTerms {
            smoothness: f32::NAN,
            distillation: f32::INFINITY,
            ..fine
        };
        let refused = check(&nan_loss, &[f32::NAN]).unwrap_err();
        assert_eq!(refused, NonFinite::Loss("smoothness"));
        assert_eq!(
            refused.to_string(),
            "the loss term `smoothness` is not finite"
        );
        let refused = check(&fine, &[0.0, 1.0, f32::NEG_INFINITY, f32::NAN]).unwrap_err();
        assert_eq!(refused, NonFinite::Gradient(Some(2)));
        assert_eq!(
            refused.to_string(),
            "the gradient is not finite (first at index 2)"
        );
        // Alone a rank checks only the gradient's sum: no index to name.
        assert_eq!(
            refused.without_index().to_string(),
            "the gradient is not finite"
        );
    }

    #[test]
    fn a_blob_of_weights_is_searched_for_a_value_that_is_not_finite() {
        use safetensors::tensor::TensorView;
        fn view(data: &[u8]) -> TensorView<'_> {
            TensorView::new(safetensors::Dtype::F32, vec![data.len() / 4], data).unwrap()
        }
        let bytes =
            |values: &[f32]| -> Vec<u8> { values.iter().flat_map(|v| v.to_le_bytes()).collect() };
        let (fine, bad) = (bytes(&[1.0, 2.0]), bytes(&[0.0, 3.0, f32::INFINITY]));
        let clean = safetensors::serialize([("a", view(&fine)), ("b", view(&fine))], None);
        assert_eq!(first_non_finite(&clean.unwrap()).unwrap(), None);
        let broken = safetensors::serialize([("a", view(&fine)), ("b.c", view(&bad))], None);
        assert_eq!(
            first_non_finite(&broken.unwrap()).unwrap(),
            Some(("b.c".to_string(), 2))
        );
        assert!(first_non_finite(b"not safetensors").is_err());
    }

    #[test]
    fn a_poisoned_gradient_fails_the_check_and_an_empty_one_stays_empty() {
        let mut gradient = vec![1.0, 2.0];
        poison(&mut gradient);
        assert_eq!(
            check(&LossTerms::default(), &gradient),
            Err(NonFinite::Gradient(Some(0)))
        );
        let mut empty: Vec<f32> = Vec::new();
        poison(&mut empty);
        assert!(empty.is_empty());
    }
}
