//! How a buffer is cut: N contiguous segments (one per rank, sizes differing by at most one
//! value), each cut into pieces of at most `piece_len` values.

use std::ops::Range;

/// The segments and pieces of a buffer of `len` values over `world` ranks.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Layout {
    len: usize,
    world: usize,
    piece_len: usize,
}

impl Layout {
    /// The layout of `len` values over `world` ranks in pieces of at most `piece_len` values;
    /// panics if `world` or `piece_len` is 0.
    pub fn new(len: usize, world: usize, piece_len: usize) -> Self {
        assert!(
            world > 0 && piece_len > 0,
            "world and piece length must be positive"
        );
        Layout {
            len,
            world,
            piece_len,
        }
    }

    /// The values of segment `s`.
    pub fn segment(&self, s: usize) -> Range<usize> {
        let base = self.len / self.world;
        let extra = self.len % self.world;
        let start = s * base + s.min(extra);
        start..start + base + usize::from(s < extra)
    }

    /// Number of pieces of segment `s` (0 for an empty segment).
    pub fn num_pieces(&self, s: usize) -> usize {
        self.segment(s).len().div_ceil(self.piece_len)
    }

    /// The values of piece `p` of segment `s`.
    pub fn piece(&self, s: usize, p: usize) -> Range<usize> {
        let segment = self.segment(s);
        let start = segment.start + p * self.piece_len;
        start..(start + self.piece_len).min(segment.end)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pieces_tile_the_buffer() {
        for (len, world, piece) in [(0, 1, 4), (10, 3, 2), (7, 4, 1), (3, 4, 5), (100, 2, 7)] {
            let layout = Layout::new(len, world, piece);
            let mut next = 0;
            for s in 0..world {
                assert!(layout.segment(s).len().abs_diff(len / world) <= 1);
                for p in 0..layout.num_pieces(s) {
                    let r = layout.piece(s, p);
                    assert_eq!(r.start, next);
                    assert!(!r.is_empty() && r.len() <= piece);
                    next = r.end;
                }
            }
            assert_eq!(next, len);
        }
    }
}
