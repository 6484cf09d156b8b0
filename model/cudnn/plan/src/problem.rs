//! One convolution as cuDNN describes it, from burn's shapes, strides and options: what the
//! descriptors are built from, what keys the algorithm cache, and what cuDNN is not asked.

use std::fmt;

use burn_backend::DType;
use burn_backend::ops::ConvOptions;

/// The three passes of a convolution, each with its own cuDNN algorithms.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Pass {
    /// `y = conv(x, w)`.
    Forward,
    /// `dx` from `dy` and `w` (cuDNN's backward data).
    Data,
    /// `dw` from `x` and `dy` (cuDNN's backward filter).
    Filter,
}

impl Pass {
    pub const ALL: [Pass; 3] = [Pass::Forward, Pass::Data, Pass::Filter];

    pub fn name(self) -> &'static str {
        match self {
            Pass::Forward => "forward",
            Pass::Data => "data gradient",
            Pass::Filter => "weight gradient",
        }
    }
}

/// A 4-D tensor's sizes and element strides as cuDNN's descriptors take them.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Layout {
    pub dims: [usize; 4],
    pub strides: [usize; 4],
}

impl Layout {
    /// NCHW, packed.
    pub fn packed(dims: [usize; 4]) -> Self {
        let [_, c, h, w] = dims;
        Layout {
            dims,
            strides: [c * h * w, h * w, w, 1],
        }
    }

    /// The layout of a burn tensor, when cuDNN can read it in place: every stride non-zero and
    /// no two elements at one address (NCHW, NHWC or any other order of packed axes, with
    /// gaps allowed). `None` asks for a contiguous copy first.
    pub fn of(shape: &[usize], strides: &[usize]) -> Option<Self> {
        let dims: [usize; 4] = shape.try_into().ok()?;
        let strides: [usize; 4] = strides.try_into().ok()?;
        let mut axes: Vec<usize> = (0..4).filter(|&a| dims[a] > 1).collect();
        axes.sort_by_key(|&a| strides[a]);
        let mut reach = 1;
        for a in axes {
            if strides[a] < reach {
                return None;
            }
            reach = strides[a] * dims[a];
        }
        // Axes of size 1 are never stepped along, but cuDNN refuses a zero stride.
        let strides = strides.map(|s| s.max(1));
        Some(Layout { dims, strides })
    }

    pub fn elements(&self) -> usize {
        self.dims.iter().product()
    }
}

/// A 2-D convolution: input `x`, filter `w` (K x C/groups x R x S, packed NCHW), output `y`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Problem {
    pub x: Layout,
    pub w: [usize; 4],
    pub y: Layout,
    pub padding: [usize; 2],
    pub stride: [usize; 2],
    pub dilation: [usize; 2],
    pub groups: usize,
}

/// Why a convolution is left to CubeCL.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Unsupported {
    /// cuDNN is asked for f32 only (the training's number format).
    DType(DType),
    /// A shape is not 4-D, or input and filter disagree.
    Shape(String),
    /// Nothing to compute.
    Empty,
    /// Beyond cuDNN's 32-bit sizes.
    TooLarge,
}

impl fmt::Display for Unsupported {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Unsupported::DType(dtype) => write!(f, "{dtype:?} tensors (cuDNN is used for f32)"),
            Unsupported::Shape(why) => f.write_str(why),
            Unsupported::Empty => f.write_str("an empty tensor"),
            Unsupported::TooLarge => f.write_str("a size beyond 2^31"),
        }
    }
}

impl Problem {
    /// The convolution of `x` (N x C x H x W) by `w` (K x C/groups x R x S) under `options`,
    /// with `y` packed NCHW; `x` is described by `x_layout` when it is read in place.
    pub fn new(
        dtypes: [DType; 2],
        x: Layout,
        w_shape: &[usize],
        options: &ConvOptions<2>,
    ) -> Result<Self, Unsupported> {
        if let Some(&dtype) = dtypes.iter().find(|&&d| d != DType::F32) {
            return Err(Unsupported::DType(dtype));
        }
        let w: [usize; 4] = w_shape
            .try_into()
            .map_err(|_| Unsupported::Shape(format!("a {}-D filter", w_shape.len())))?;
        let [n, c, h, width] = x.dims;
        let groups = options.groups;
        if groups == 0 || c != w[1] * groups || !w[0].is_multiple_of(groups) {
            return Err(Unsupported::Shape(format!(
                "input channels {c} against filter {w:?} in {groups} groups"
            )));
        }
        let out = |size: usize, axis: usize| {
            let span = options.dilation[axis] * (w[2 + axis] - 1) + 1;
            let padded = size + 2 * options.padding[axis];
            (padded >= span).then(|| (padded - span) / options.stride[axis] + 1)
        };
        let (Some(oh), Some(ow)) = (out(h, 0), out(width, 1)) else {
            return Err(Unsupported::Shape(format!(
                "filter {w:?} larger than the padded input {h}x{width}"
            )));
        };
        let y = Layout::packed([n, w[0], oh, ow]);
        if x.elements() == 0 || y.elements() == 0 || w.contains(&0) {
            return Err(Unsupported::Empty);
        }
        let limit = i32::MAX as usize;
        if [x.elements(), y.elements(), w.iter().product()]
            .iter()
            .any(|&e| e > limit)
        {
            return Err(Unsupported::TooLarge);
        }
        Ok(Problem {
            x,
            w,
            y,
            padding: options.padding,
            stride: options.stride,
            dilation: options.dilation,
            groups,
        })
    }

    /// The problem of a pass whose gradient `dy` has layout `dy` (the output's shape).
    pub fn with_output_layout(mut self, dy: Layout) -> Self {
        debug_assert_eq!(dy.dims, self.y.dims);
        self.y = dy;
        self
    }

    /// What names a cached algorithm: the pass, every size and stride, and the math mode.
    pub fn key(&self, pass: Pass, tf32: bool) -> String {
        let list = |v: &[usize]| {
            v.iter()
                .map(|x| x.to_string())
                .collect::<Vec<_>>()
                .join(",")
        };
        format!(
            "{pass:?} x{}/{} w{} y{}/{} pad{} stride{} dil{} g{} {}",
            list(&self.x.dims),
            list(&self.x.strides),
            list(&self.w),
            list(&self.y.dims),
            list(&self.y.strides),
            list(&self.padding),
            list(&self.stride),
            list(&self.dilation),
            self.groups,
            if tf32 { "tf32" } else { "fp32" },
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn options(stride: usize, padding: usize) -> ConvOptions<2> {
        ConvOptions::new([stride; 2], [padding; 2], [1, 1], 1)
    }

    #[test]
    fn the_first_resnet_convolution_halves_the_image() {
        let x = Layout::packed([12, 3, 192, 640]);
        let problem = Problem::new([DType::F32; 2], x, &[64, 3, 7, 7], &options(2, 3)).unwrap();
        assert_eq!(problem.y.dims, [12, 64, 96, 320]);
        assert_eq!(problem.y.strides, [64 * 96 * 320, 96 * 320, 320, 1]);
        // A 1x1 stride-2 downsample of ResNet's layer 2.
        let x = Layout::packed([12, 64, 48, 160]);
        let problem = Problem::new([DType::F32; 2], x, &[128, 64, 1, 1], &options(2, 0)).unwrap();
        assert_eq!(problem.y.dims, [12, 128, 24, 80]);
    }

    #[test]
    fn layouts_read_in_place_are_any_packed_order_and_others_need_a_copy() {
        let nchw = Layout::of(&[2, 3, 4, 5], &[60, 20, 5, 1]).unwrap();
        assert_eq!(nchw, Layout::packed([2, 3, 4, 5]));
        // NHWC memory seen as NCHW, as burn-cubecl's convolutions may return it.
        let nhwc = Layout::of(&[2, 3, 4, 5], &[60, 1, 15, 3]).unwrap();
        assert_eq!(nhwc.strides, [60, 1, 15, 3]);
        // A slice of channels keeps its parent's strides: gaps are fine.
        assert!(Layout::of(&[2, 3, 4, 5], &[120, 20, 5, 1]).is_some());
        // A broadcast (stride 0 over a real axis) or overlapping rows are not.
        assert_eq!(Layout::of(&[2, 3, 4, 5], &[60, 0, 5, 1]), None);
        assert_eq!(Layout::of(&[2, 3, 4, 5], &[60, 20, 4, 1]), None);
        assert_eq!(Layout::of(&[3, 4, 5], &[20, 5, 1]), None);
        // An axis of size 1 may have any stride; cuDNN gets a non-zero one.
        assert_eq!(
            Layout::of(&[1, 3, 4, 5], &[0, 20, 5, 1]).unwrap().strides[0],
            1
        );
    }

    #[test]
    fn grouped_depthwise_and_dilated_convolutions_are_described() {
        // MPViT's depthwise 3x3: 64 groups of one channel.
        let x = Layout::packed([1, 64, 24, 80]);
        let depthwise = ConvOptions::new([1, 1], [1, 1], [1, 1], 64);
        let problem = Problem::new([DType::F32; 2], x, &[64, 1, 3, 3], &depthwise).unwrap();
        assert_eq!((problem.groups, problem.y.dims), (64, [1, 64, 24, 80]));
        let dilated = ConvOptions::new([1, 1], [2, 2], [2, 2], 1);
        let problem = Problem::new([DType::F32; 2], x, &[8, 64, 3, 3], &dilated).unwrap();
        assert_eq!(problem.y.dims, [1, 8, 24, 80]);
    }

    #[test]
    fn what_cudnn_is_not_asked_says_why() {
        let x = Layout::packed([1, 3, 8, 8]);
        let f16 = Problem::new([DType::F16, DType::F32], x, &[4, 3, 3, 3], &options(1, 1));
        assert_eq!(f16, Err(Unsupported::DType(DType::F16)));
        let channels = Problem::new([DType::F32; 2], x, &[4, 2, 3, 3], &options(1, 1));
        assert!(
            matches!(channels, Err(Unsupported::Shape(_))),
            "{channels:?}"
        );
        let too_big = Problem::new([DType::F32; 2], x, &[4, 3, 11, 11], &options(1, 1));
        assert!(matches!(too_big, Err(Unsupported::Shape(_))), "{too_big:?}");
        let empty = Problem::new(
            [DType::F32; 2],
            Layout::packed([0, 3, 8, 8]),
            &[4, 3, 3, 3],
            &options(1, 1),
        );
        assert_eq!(empty, Err(Unsupported::Empty));
    }

    #[test]
    fn keys_tell_apart_every_size_stride_layout_pass_and_math_mode() {
        let x = Layout::packed([12, 64, 48, 160]);
        let base = Problem::new([DType::F32; 2], x, &[64, 64, 3, 3], &options(1, 1)).unwrap();
        let nhwc = Layout::of(&[12, 64, 48, 160], &[64 * 48 * 160, 1, 160 * 64, 64]).unwrap();
        let others = [
            Problem::new(
                [DType::F32; 2],
                Layout::packed([4, 64, 48, 160]),
                &[64, 64, 3, 3],
                &options(1, 1),
            )
            .unwrap(),
            Problem::new([DType::F32; 2], x, &[64, 64, 3, 3], &options(2, 1)).unwrap(),
            Problem::new([DType::F32; 2], nhwc, &[64, 64, 3, 3], &options(1, 1)).unwrap(),
            base.with_output_layout(
                Layout::of(&[12, 64, 48, 160], &[64 * 48 * 160, 1, 160 * 64, 64]).unwrap(),
            ),
        ];
        let key = base.key(Pass::Forward, true);
        for other in others {
            assert_ne!(other.key(Pass::Forward, true), key);
        }
        assert_ne!(base.key(Pass::Data, true), key);
        assert_ne!(base.key(Pass::Forward, false), key);
        assert_eq!(base.key(Pass::Forward, true), key);
    }
}
