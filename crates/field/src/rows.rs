//! A set of hash-table rows, one bit each: a model's tables have millions
//! of rows, and the optimiser keeps which of them changed between two
//! snapshots ([`crate::ChangedRows`]) for every model for the whole run.
//!
//! Bits are numbered from the least significant bit of the first word, so
//! [`RowSet::push_mask`] writes the snapshot format's row mask (row `r` in
//! bit `r % 8` of byte `r / 8`) straight from the words.

/// Rows `0..len`, each in the set or not. Bits past `len` stay zero.
#[derive(Debug, Clone, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub struct RowSet {
    words: Vec<u64>,
    len: usize,
}

impl RowSet {
    /// `len` rows, none in the set.
    pub fn new(len: usize) -> RowSet {
        RowSet { words: vec![0; len.div_ceil(64)], len }
    }

    /// `len` rows, all in the set.
    pub fn all(len: usize) -> RowSet {
        RowSet::from_fn(len, |_| true)
    }

    /// Row `r` in the set where `f(r)`.
    pub fn from_fn(len: usize, f: impl Fn(usize) -> bool) -> RowSet {
        let mut s = RowSet::new(len);
        (0..len).filter(|&r| f(r)).for_each(|r| s.insert(r));
        s
    }

    /// Rows the set ranges over (in it or not).
    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn contains(&self, row: usize) -> bool {
        row < self.len && self.words[row / 64] >> (row % 64) & 1 == 1
    }

    /// Adds `row` (ignored past the end).
    pub fn insert(&mut self, row: usize) {
        if row < self.len {
            self.words[row / 64] |= 1 << (row % 64);
        }
    }

    /// Adds row `offset + i` for every marked `i` (a level's touched rows).
    pub fn insert_marked(&mut self, offset: usize, marks: &[bool]) {
        for (i, _) in marks.iter().enumerate().filter(|(_, &m)| m) {
            self.insert(offset + i);
        }
    }

    /// Rows in the set.
    pub fn count(&self) -> usize {
        self.words.iter().map(|w| w.count_ones() as usize).sum()
    }

    /// Adds every row of `other` (of the same length).
    pub fn union_with(&mut self, other: &RowSet) {
        self.words.iter_mut().zip(&other.words).for_each(|(a, b)| *a |= b);
    }

    /// Empties the set.
    pub fn clear(&mut self) {
        self.words.fill(0);
    }

    /// Appends the set as `len.div_ceil(8)` bytes, row `r` in bit `r % 8`
    /// of byte `r / 8`.
    pub fn push_mask(&self, out: &mut Vec<u8>) {
        let bytes = self.words.iter().flat_map(|w| w.to_le_bytes());
        out.extend(bytes.take(self.len.div_ceil(8)));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_in_and_out_of_the_set() {
        let mut s = RowSet::new(130);
        for r in [0, 63, 64, 129, 130, 1000] {
            s.insert(r);
        }
        assert_eq!(s.count(), 4, "rows past the end are ignored");
        assert!(s.contains(0) && s.contains(63) && s.contains(64) && s.contains(129));
        assert!(!s.contains(1) && !s.contains(130));
        let mut t = RowSet::new(130);
        t.insert_marked(100, &[true, false, true]);
        assert!(t.contains(100) && !t.contains(101) && t.contains(102));
        t.union_with(&s);
        assert_eq!(t.count(), 6);
        t.clear();
        assert_eq!((t.count(), t.len()), (0, 130));
        assert_eq!(RowSet::all(70).count(), 70);
    }

    /// The mask bytes are those of packing the rows eight to a byte, first
    /// row in the lowest bit.
    #[test]
    fn the_mask_packs_rows_lowest_bit_first() {
        let rows: Vec<bool> = (0..77).map(|r| r % 3 == 0 || r == 76).collect();
        let want: Vec<u8> = rows
            .chunks(8)
            .map(|byte| byte.iter().enumerate().fold(0u8, |acc, (i, &m)| acc | (u8::from(m) << i)))
            .collect();
        let mut got = Vec::new();
        RowSet::from_fn(rows.len(), |r| rows[r]).push_mask(&mut got);
        assert_eq!(got, want);
    }
}
