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

/// A traversal that sees each selected float tensor with its path: the module walk and path
/// bookkeeping live in [`Walk`], what happens to a tensor in these two traits.
trait VisitSelected<B: Backend> {
    fn visit<const D: usize>(&mut self, path: &str, param: &Param<Tensor<B, D>>);
}

trait MapSelected<B: Backend> {
    fn map<const D: usize>(&mut self, param: Param<Tensor<B, D>>) -> Param<Tensor<B, D>>;
}

/// Tracks the dotted path of the module being walked and hands selected tensors on.
struct Walk<T> {
    path: Vec<String>,
    select: Select,
    inner: T,
}

impl<T> Walk<T> {
    fn new(select: Select, inner: T) -> Self {
        Walk {
            path: Vec::new(),
            select,
            inner,
        }
    }

    fn selected(&self) -> Option<String> {
        let path = self.path.join(".");
        self.select.includes(&path).then_some(path)
    }
}

impl<B: Backend, T: VisitSelected<B>> ModuleVisitor<B> for Walk<T> {
    fn enter_module(&mut self, name: &str, _: &str) {
        self.path.push(name.to_string());
    }
    fn exit_module(&mut self, _: &str, _: &str) {
        self.path.pop();
    }
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<B, D>>) {
        if let Some(path) = self.selected() {
            self.inner.visit(&path, param);
        }
    }
}

impl<B: Backend, T: MapSelected<B>> ModuleMapper<B> for Walk<T> {
    fn enter_module(&mut self, name: &str, _: &str) {
        self.path.push(name.to_string());
    }
    fn exit_module(&mut self, _: &str, _: &str) {
        self.path.pop();
    }
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<B, D>>) -> Param<Tensor<B, D>> {
        match self.selected() {
            Some(_) => self.inner.map(param),
            None => param,
        }
    }
}

struct Flat<F>(F);

impl<B: Backend, F: FnMut(&str, Tensor<B, 1>)> VisitSelected<B> for Flat<F> {
    fn visit<const D: usize>(&mut self, path: &str, param: &Param<Tensor<B, D>>) {
        let value = param.val();
        let n = value.shape().num_elements();
        (self.0)(path, value.reshape([n]));
    }
}

/// Call `f(path, flattened tensor)` for each selected tensor, in order.
pub fn visit_flat<B: Backend, M: Module<B>>(
    module: &M,
    select: Select,
    f: impl FnMut(&str, Tensor<B, 1>),
) {
    module.visit(&mut Walk::new(select, Flat(f)));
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

/// Replaces each selected tensor by the next slice of a flat tensor.
struct FromFlat<B: Backend> {
    flat: Tensor<B, 1>,
    offset: usize,
}

impl<B: Backend> MapSelected<B> for FromFlat<B> {
    fn map<const D: usize>(&mut self, param: Param<Tensor<B, D>>) -> Param<Tensor<B, D>> {
        let (id, value, mapper) = param.consume();
        let shape = value.shape();
        let range = self.offset..self.offset + shape.num_elements();
        self.offset = range.end;
        Param::from_mapped_value(id, self.flat.clone().slice(range).reshape(shape), mapper)
    }
}

/// Replace the selected tensors, in order, by consecutive slices of `flat`.
pub fn unflatten<B: Backend, M: Module<B>>(module: M, select: Select, flat: Tensor<B, 1>) -> M {
    let mut walk = Walk::new(select, FromFlat { flat, offset: 0 });
    let module = module.map(&mut walk);
    assert_eq!(
        walk.inner.offset,
        walk.inner.flat.dims()[0],
        "flat tensor does not match the module's size"
    );
    module
}

struct Gradients<'a, B: AutodiffBackend> {
    grads: &'a B::Gradients,
    parts: Vec<Tensor<B::InnerBackend, 1>>,
}

impl<B: AutodiffBackend> VisitSelected<B> for Gradients<'_, B> {
    fn visit<const D: usize>(&mut self, _: &str, param: &Param<Tensor<B, D>>) {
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
    let mut walk = Walk::new(
        Select::Params,
        Gradients::<B> {
            grads,
            parts: Vec::new(),
        },
    );
    module.visit(&mut walk);
    Tensor::cat(walk.inner.parts, 0)
}

struct RequireGrad;

impl<B: AutodiffBackend> MapSelected<B> for RequireGrad {
    fn map<const D: usize>(&mut self, param: Param<Tensor<B, D>>) -> Param<Tensor<B, D>> {
        param.set_require_grad(true)
    }
}

/// Mark every trainable parameter as requiring a gradient. A module rebuilt from its inner
/// (non-autodiff) form loses that flag wherever a tensor was replaced on the inner side.
pub fn require_grad<B: AutodiffBackend, M: Module<B>>(module: M) -> M {
    module.map(&mut Walk::new(Select::Params, RequireGrad))
}
