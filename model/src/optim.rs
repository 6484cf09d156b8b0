//! AdamW with PyTorch's update rule on the flattened parameters, so that its state is three
//! plain vectors (step, first and second moments) that checkpoint and compare trivially.

use burn::tensor::Tensor;
use burn::tensor::backend::Backend;
use config::OptimizerConfig;

/// AdamW's state over the flattened parameters.
#[derive(Clone, Debug)]
pub struct AdamW<B: Backend> {
    /// Steps taken so far (PyTorch's `step`), for the bias correction.
    pub step: u64,
    /// First moment estimate, one value per parameter.
    pub exp_avg: Tensor<B, 1>,
    /// Second moment estimate (of squared gradients), one value per parameter.
    pub exp_avg_sq: Tensor<B, 1>,
}

impl<B: Backend> AdamW<B> {
    /// The state before the first step for `num_params` parameters: step 0, zero moments.
    pub fn new(num_params: usize, device: &B::Device) -> Self {
        Self {
            step: 0,
            exp_avg: Tensor::zeros([num_params], device),
            exp_avg_sq: Tensor::zeros([num_params], device),
        }
    }

    /// One step of `torch.optim.AdamW` (decoupled weight decay, bias correction).
    pub fn update(
        &mut self,
        config: &OptimizerConfig,
        lr: f64,
        params: Tensor<B, 1>,
        grads: Tensor<B, 1>,
    ) -> Tensor<B, 1> {
        self.step += 1;
        let (b1, b2) = (config.beta1, config.beta2);
        let bias1 = 1.0 - b1.powi(self.step as i32);
        let bias2 = 1.0 - b2.powi(self.step as i32);
        // The moments are taken out, not cloned: an op on a tensor nothing else holds may
        // write in place (the CPU backend does), where a clone costs a buffer of every
        // parameter per op.
        let exp_avg = take(&mut self.exp_avg) * b1 + grads.clone() * (1.0 - b1);
        let exp_avg_sq = take(&mut self.exp_avg_sq) * b2 + grads.square() * (1.0 - b2);
        let denom = exp_avg_sq.clone().sqrt() / bias2.sqrt() + config.epsilon;
        let step = exp_avg.clone() / denom * (lr / bias1);
        (self.exp_avg, self.exp_avg_sq) = (exp_avg, exp_avg_sq);
        params * (1.0 - lr * config.weight_decay) - step
    }
}

/// `tensor`, leaving an empty one in its place.
fn take<B: Backend>(tensor: &mut Tensor<B, 1>) -> Tensor<B, 1> {
    let device = tensor.device();
    std::mem::replace(tensor, Tensor::empty([0], &device))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend::Cpu;
    use burn::tensor::TensorData;

    /// Three steps against `torch.optim.AdamW`'s rule written out in f64 for each value.
    #[test]
    fn matches_torchs_update_rule() {
        let config = OptimizerConfig::default();
        let lr = 0.1;
        let device = Default::default();
        let tensor = |v: &[f64]| {
            let v: Vec<f32> = v.iter().map(|&x| x as f32).collect();
            Tensor::<Cpu, 1>::from_data(TensorData::new(v, [3]), &device)
        };
        let mut expected = [1.0, -2.0, 0.5];
        let (mut m, mut v) = ([0.0; 3], [0.0; 3]);
        let mut params = tensor(&expected);
        let mut adamw = AdamW::<Cpu>::new(3, &device);
        for (t, grads) in [[0.5, -1.0, 0.0], [0.25, 2.0, -0.125], [-0.5, 0.0, 1.0]]
            .iter()
            .enumerate()
        {
            params = adamw.update(&config, lr, params, tensor(grads));
            let t = t as i32 + 1;
            for i in 0..3 {
                let g = grads[i];
                m[i] = 0.9 * m[i] + 0.1 * g;
                v[i] = 0.999 * v[i] + 0.001 * g * g;
                let denom = (v[i] / (1.0 - 0.999f64.powi(t))).sqrt() + 1e-8;
                expected[i] =
                    expected[i] * (1.0 - lr * 1e-2) - lr / (1.0 - 0.9f64.powi(t)) * m[i] / denom;
            }
        }
        let found = params.into_data().to_vec::<f32>().unwrap();
        for (f, e) in found.iter().zip(expected) {
            assert!(
                (*f as f64 - e).abs() < 1e-6,
                "{found:?} against {expected:?}"
            );
        }
        assert_eq!(adamw.step, 3);
    }
}
