//! Parameters by path, flattened: the common currency of the optimiser, the all-reduce and
//! BatchNorm statistics averaging. Order is the modules' field order, identical in every
//! process; paths make it checkable.

use burn::module::{AutodiffModule, Module, ModuleMapper, ModuleVisitor, Param};
use burn::tensor::Tensor;
use burn::tensor::backend::{AutodiffBackend, Backend};

/// BatchNorm running statistics: state, not trained, absent from gradients.
pub fn is_running_stat(path: &str) -> bool {
    path.rsplit('.')
        .next()
        .is_some_and(|last| last.starts_with("running_"))
}

/// Which float tensors of a module a traversal touches.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Select {
    /// Trainable parameters.
    Params,
    /// BatchNorm running statistics.
    RunningStats,
}

impl Select {
    fn includes(self, path: &str) -> bool {
        is_running_stat(path) == (self == Select::RunningStats)
    }
}

struct PathStack(Vec<String>);

impl PathStack {
    fn path(&self) -> String {
        self.0.join(".")
    }
}

struct FlatVisitor<'a, F> {
    stack: PathStack,
    select: Select,
    f: &'a mut F,
}

impl<B: Backend, F: FnMut(&str, Tensor<B, 1>)> ModuleVisitor<B> for FlatVisitor<'_, F> {
    fn enter_module(&mut self, name: &str, _: &str) {
        self.stack.0.push(name.to_string());
    }
    fn exit_module(&mut self, _: &str, _: &str) {
        self.stack.0.pop();
    }
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<B, D>>) {
        let path = self.stack.path();
        if self.select.includes(&path) {
            let value = param.val();
            let n = value.shape().num_elements();
            (self.f)(&path, value.reshape([n]));
        }
    }
}

/// Call `f(path, flattened tensor)` for each selected tensor, in order.
pub fn visit_flat<B: Backend, M: Module<B>>(
    module: &M,
    select: Select,
    mut f: impl FnMut(&str, Tensor<B, 1>),
) {
    module.visit(&mut FlatVisitor {
        stack: PathStack(Vec::new()),
        select,
        f: &mut f,
    });
}

/// All selected tensors concatenated, `[total]`.
pub fn flatten<B: Backend, M: Module<B>>(module: &M, select: Select) -> Tensor<B, 1> {
    let mut parts = Vec::new();
    visit_flat(module, select, |_, t| parts.push(t));
    Tensor::cat(parts, 0)
}

/// Names and sizes of the selected tensors, in order.
pub fn layout<B: Backend, M: Module<B>>(module: &M, select: Select) -> Vec<(String, usize)> {
    let mut entries = Vec::new();
    visit_flat(module, select, |path, t| {
        entries.push((path.to_string(), t.dims()[0]))
    });
    entries
}

struct FlatMapper<'a, F> {
    stack: PathStack,
    select: Select,
    offset: usize,
    f: &'a mut F,
}

impl<B: Backend, F: FnMut(std::ops::Range<usize>) -> Tensor<B, 1>> ModuleMapper<B>
    for FlatMapper<'_, F>
{
    fn enter_module(&mut self, name: &str, _: &str) {
        self.stack.0.push(name.to_string());
    }
    fn exit_module(&mut self, _: &str, _: &str) {
        self.stack.0.pop();
    }
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<B, D>>) -> Param<Tensor<B, D>> {
        if !self.select.includes(&self.stack.path()) {
            return param;
        }
        let (id, value, mapper) = param.consume();
        let shape = value.shape();
        let n = shape.num_elements();
        let replacement = (self.f)(self.offset..self.offset + n).reshape(shape);
        self.offset += n;
        Param::from_mapped_value(id, replacement, mapper)
    }
}

/// Replace the selected tensors, in order, by consecutive slices of `flat`.
pub fn unflatten<B: Backend, M: Module<B>>(module: M, select: Select, flat: Tensor<B, 1>) -> M {
    let mut take = |range: std::ops::Range<usize>| flat.clone().slice(range);
    let mut mapper = FlatMapper {
        stack: PathStack(Vec::new()),
        select,
        offset: 0,
        f: &mut take,
    };
    let module = module.map(&mut mapper);
    assert_eq!(
        mapper.offset,
        flat.dims()[0],
        "flat tensor does not match the module's size"
    );
    module
}

struct GradientVisitor<'a, B: AutodiffBackend> {
    stack: PathStack,
    grads: &'a B::Gradients,
    parts: Vec<Tensor<B::InnerBackend, 1>>,
}

impl<B: AutodiffBackend> ModuleVisitor<B> for GradientVisitor<'_, B> {
    fn enter_module(&mut self, name: &str, _: &str) {
        self.stack.0.push(name.to_string());
    }
    fn exit_module(&mut self, _: &str, _: &str) {
        self.stack.0.pop();
    }
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<B, D>>) {
        if !Select::Params.includes(&self.stack.path()) {
            return;
        }
        let value = param.val();
        let n = value.shape().num_elements();
        // A parameter the loss does not reach has no gradient: it contributes zeros.
        let grad = value
            .grad(self.grads)
            .map(|g| g.reshape([n]))
            .unwrap_or_else(|| Tensor::zeros([n], &value.device()));
        self.parts.push(grad);
    }
}

/// The gradient of every trainable parameter, flattened in parameter order.
pub fn flat_gradients<B: AutodiffBackend, M: AutodiffModule<B>>(
    module: &M,
    grads: &B::Gradients,
) -> Tensor<B::InnerBackend, 1> {
    let mut visitor = GradientVisitor::<B> {
        stack: PathStack(Vec::new()),
        grads,
        parts: Vec::new(),
    };
    module.visit(&mut visitor);
    Tensor::cat(visitor.parts, 0)
}

struct RequireGrad(PathStack);

impl<B: AutodiffBackend> ModuleMapper<B> for RequireGrad {
    fn enter_module(&mut self, name: &str, _: &str) {
        self.0.0.push(name.to_string());
    }
    fn exit_module(&mut self, _: &str, _: &str) {
        self.0.0.pop();
    }
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<B, D>>) -> Param<Tensor<B, D>> {
        if Select::Params.includes(&self.0.path()) {
            param.set_require_grad(true)
        } else {
            param
        }
    }
}

/// Mark every trainable parameter as requiring a gradient. A module rebuilt from its inner
/// (non-autodiff) form loses that flag wherever a tensor was replaced on the inner side.
pub fn require_grad<B: AutodiffBackend, M: Module<B>>(module: M) -> M {
    module.map(&mut RequireGrad(PathStack(Vec::new())))
}
