//! Fixed-width bitsets: the per-step sentence sets of the grammar and the temporal logic.

#[derive(Clone, Copy, PartialEq, Eq, Hash, Debug)]
pub struct Bits<const W: usize>(pub [u64; W]);

impl<const W: usize> Default for Bits<W> {
    fn default() -> Self {
        Bits([0; W])
    }
}

impl<const W: usize> Bits<W> {
    pub const CAPACITY: usize = W * 64;

    #[inline]
    pub fn set(&mut self, i: usize) {
        self.0[i >> 6] |= 1 << (i & 63);
    }

    #[inline]
    pub fn get(&self, i: usize) -> bool {
        self.0[i >> 6] >> (i & 63) & 1 == 1
    }

    #[inline]
    pub fn or(&mut self, o: &Self) {
        for (a, b) in self.0.iter_mut().zip(o.0) {
            *a |= b;
        }
    }

    #[inline]
    pub fn and(&self, o: &Self) -> Self {
        Bits(std::array::from_fn(|k| self.0[k] & o.0[k]))
    }

    #[inline]
    pub fn and_not(&self, o: &Self) -> Self {
        Bits(std::array::from_fn(|k| self.0[k] & !o.0[k]))
    }

    pub fn is_empty(&self) -> bool {
        self.0.iter().all(|&w| w == 0)
    }

    pub fn count(&self) -> usize {
        self.0.iter().map(|w| w.count_ones() as usize).sum()
    }

    /// Set bits in increasing order.
    pub fn ones(&self) -> impl Iterator<Item = usize> + '_ {
        ones_in(&self.0, 0)
    }

    /// Set bits of words `from..to`, as indices into the whole set.
    pub fn ones_in_words(&self, from: usize, to: usize) -> impl Iterator<Item = usize> + '_ {
        ones_in(&self.0[from..to], from * 64)
    }
}

fn ones_in(words: &[u64], base: usize) -> impl Iterator<Item = usize> + '_ {
    words.iter().enumerate().flat_map(move |(k, &w)| {
        let mut w = w;
        std::iter::from_fn(move || {
            (w != 0).then(|| {
                let b = w.trailing_zeros() as usize;
                w &= w - 1;
                base + k * 64 + b
            })
        })
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ones_are_sorted_and_complete() {
        let mut b = Bits::<3>::default();
        for i in [0, 5, 63, 64, 130, 191] {
            b.set(i);
        }
        assert_eq!(b.ones().collect::<Vec<_>>(), vec![0, 5, 63, 64, 130, 191]);
        assert_eq!(b.ones_in_words(1, 2).collect::<Vec<_>>(), vec![64]);
        assert_eq!(b.count(), 6);
        assert!(b.get(130) && !b.get(131));
    }
}
