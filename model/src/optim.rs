//! AdamW with PyTorch's update rule on the flattened parameters, so that its state is three
//! plain vectors (step, first and second moments) that checkpoint and compare trivially.

use burn::tensor::Tensor;
use burn::tensor::backend::Backend;

use crate::config::OptimizerConfig;

#[derive(Clone, Debug)]
pub struct AdamW<B: Backend> {
    pub step: u64,
    pub exp_avg: Tensor<B, 1>,
    pub exp_avg_sq: Tensor<B, 1>,
}

impl<B: Backend> AdamW<B> {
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
        let params = params * (1.0 - lr * config.weight_decay);
        self.exp_avg = self.exp_avg.clone() * b1 + grads.clone() * (1.0 - b1);
        self.exp_avg_sq = self.exp_avg_sq.clone() * b2 + grads.square() * (1.0 - b2);
        let bias1 = 1.0 - b1.powi(self.step as i32);
        let bias2 = 1.0 - b2.powi(self.step as i32);
        let denom = self.exp_avg_sq.clone().sqrt() / bias2.sqrt() + config.epsilon;
        params - self.exp_avg.clone() / denom * (lr / bias1)
    }
}
