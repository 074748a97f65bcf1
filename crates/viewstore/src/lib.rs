//! newton-viewstore: views' pixels within a byte budget, for any stream
//! length.
//!
//! A long run keeps thousands of views (a training keyframe's pixels for
//! the trainer, a test view's ground truth for the metric sink; 2.15 MB
//! each at 640x480), so their pixels cannot all stay in memory.
//! [`ViewStore`] keeps the most recently used up to `budget` bytes and
//! writes the others, once each (pixels never change; each view's small
//! metadata, such as its pose, stays in memory and may change), to an
//! unnamed temporary file. [`ViewStore::make_resident`] brings the views
//! about to be used back into memory while they fit the budget; the others
//! are read from the file, a pixel ([`ViewStore::pixel`]) or a whole view
//! ([`ViewStore::pixels`]) at a time, with the OS's page cache, not this
//! process, holding them. The data read back is the data written: what a
//! stage computes from it does not depend on the budget.

use std::borrow::Cow;
use std::collections::BTreeMap;
use std::fs::File;
use std::io::{self, Seek, SeekFrom, Write};

/// A view's pixels: RGB8 row-major, and z-depth in metres (0 where
/// unmeasured), one per pixel.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Pixels {
    pub rgb: Vec<u8>,
    pub depth: Vec<f32>,
}

impl Pixels {
    /// Bytes they take in memory.
    pub fn bytes(&self) -> usize {
        self.rgb.len() + 4 * self.depth.len()
    }
}

#[derive(Debug)]
struct Entry<M> {
    meta: M,
    /// Empty while only in the file.
    pixels: Pixels,
    resident: bool,
    /// Where the pixels are in the file, once written (rgb, then depth).
    offset: Option<u64>,
    /// Pixel counts, to read them back.
    rgb_len: usize,
    depth_len: usize,
    last_use: u64,
}

impl<M> Entry<M> {
    fn pixel_bytes(&self) -> usize {
        self.rgb_len + 4 * self.depth_len
    }
}

/// What the store did, for a stage's log.
#[derive(Debug, Default, Clone, Copy, PartialEq)]
pub struct StoreStats {
    /// Views written to the file (each at most once).
    pub written: u64,
    /// Views brought back into memory from the file.
    pub read_back: u64,
    pub peak_resident_bytes: usize,
}

/// Views by id, each with metadata `M` always in memory and pixels in
/// memory or in the file; see the crate documentation.
#[derive(Debug)]
pub struct ViewStore<M> {
    entries: BTreeMap<u64, Entry<M>>,
    budget: usize,
    resident_bytes: usize,
    tick: u64,
    file: Option<File>,
    file_len: u64,
    stats: StoreStats,
}

impl<M> ViewStore<M> {
    /// A store keeping up to `budget` bytes of pixels in memory.
    pub fn new(budget: usize) -> ViewStore<M> {
        ViewStore {
            entries: BTreeMap::new(),
            budget,
            resident_bytes: 0,
            tick: 0,
            file: None,
            file_len: 0,
            stats: StoreStats::default(),
        }
    }

    /// Adds (or replaces) view `id`, in memory: the budget is restored by
    /// the next [`ViewStore::make_resident`].
    pub fn insert(&mut self, id: u64, meta: M, pixels: Pixels) {
        self.remove(id);
        let (rgb_len, depth_len) = (pixels.rgb.len(), pixels.depth.len());
        self.resident_bytes += pixels.bytes();
        self.stats.peak_resident_bytes = self.stats.peak_resident_bytes.max(self.resident_bytes);
        let entry = Entry { meta, pixels, resident: true, offset: None, rgb_len, depth_len, last_use: self.tick };
        self.entries.insert(id, entry);
    }

    pub fn remove(&mut self, id: u64) {
        if let Some(e) = self.entries.remove(&id) {
            if e.resident {
                self.resident_bytes -= e.pixel_bytes();
            }
        }
    }

    pub fn contains(&self, id: u64) -> bool {
        self.entries.contains_key(&id)
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// The views' ids, in order.
    pub fn ids(&self) -> impl Iterator<Item = u64> + '_ {
        self.entries.keys().copied()
    }

    /// View `id`'s metadata, whether or not its pixels are in memory.
    pub fn meta(&self, id: u64) -> Option<&M> {
        self.entries.get(&id).map(|e| &e.meta)
    }

    /// View `id`'s metadata, to change it (a pose update).
    pub fn meta_mut(&mut self, id: u64) -> Option<&mut M> {
        self.entries.get_mut(&id).map(|e| &mut e.meta)
    }

    /// View `id`'s pixels: borrowed while in memory, else read back from
    /// the file (a copy; the view stays out of memory).
    pub fn pixels(&self, id: u64) -> io::Result<Cow<'_, Pixels>> {
        let e = self.entries.get(&id).ok_or_else(|| io::Error::other(format!("no view {id}")))?;
        if e.resident {
            return Ok(Cow::Borrowed(&e.pixels));
        }
        Ok(Cow::Owned(self.read_pixels(id, e)?))
    }

    /// Pixel `p` of view `id` (colour, depth in metres), from memory or
    /// from the file.
    pub fn pixel(&self, id: u64, p: usize) -> io::Result<([u8; 3], f32)> {
        let e = self.entries.get(&id).ok_or_else(|| io::Error::other(format!("no view {id}")))?;
        if 3 * p + 3 > e.rgb_len || p >= e.depth_len {
            return Err(io::Error::other("pixel out of the image"));
        }
        if e.resident {
            let (rgb, depth) = (&e.pixels.rgb[3 * p..3 * p + 3], e.pixels.depth[p]);
            return Ok(([rgb[0], rgb[1], rgb[2]], depth));
        }
        let (file, offset) = self.file_of(id, e)?;
        let (mut rgb, mut depth) = ([0u8; 3], [0u8; 4]);
        read_exact_at(file, &mut rgb, offset + 3 * p as u64)?;
        read_exact_at(file, &mut depth, offset + (e.rgb_len + 4 * p) as u64)?;
        Ok((rgb, f32::from_le_bytes(depth)))
    }

    /// Brings `ids` (the views about to be used, most wanted first) into
    /// memory while they fit the budget, making room by writing out the
    /// least recently used others; the rest stay in the file.
    pub fn make_resident(&mut self, ids: &[u64]) -> io::Result<()> {
        self.tick += 1;
        for &k in ids {
            if let Some(e) = self.entries.get_mut(&k) {
                e.last_use = self.tick;
            }
        }
        for &k in ids {
            let Some(bytes) = self.entries.get(&k).filter(|e| !e.resident).map(Entry::pixel_bytes) else {
                continue;
            };
            while self.resident_bytes + bytes > self.budget {
                let Some(old) = self.least_recently_used() else { break };
                self.write_out(old)?;
            }
            if self.resident_bytes + bytes <= self.budget {
                let Some(e) = self.entries.get(&k) else { continue };
                let pixels = self.read_pixels(k, e)?;
                if let Some(e) = self.entries.get_mut(&k) {
                    e.pixels = pixels;
                    e.resident = true;
                }
                self.resident_bytes += bytes;
                self.stats.read_back += 1;
            }
        }
        while self.resident_bytes > self.budget {
            let Some(old) = self.least_recently_used() else { break };
            self.write_out(old)?;
        }
        self.stats.peak_resident_bytes = self.stats.peak_resident_bytes.max(self.resident_bytes);
        Ok(())
    }

    pub fn stats(&self) -> StoreStats {
        self.stats
    }

    /// The resident view used longest ago, not by the current call.
    fn least_recently_used(&self) -> Option<u64> {
        self.entries
            .iter()
            .filter(|(_, e)| e.resident && e.last_use < self.tick)
            .min_by_key(|(&k, e)| (e.last_use, k))
            .map(|(&k, _)| k)
    }

    fn write_out(&mut self, id: u64) -> io::Result<()> {
        let Some(e) = self.entries.get_mut(&id) else { return Ok(()) };
        if e.offset.is_none() {
            if self.file.is_none() {
                self.file = Some(tempfile::tempfile()?);
            }
            let file = self.file.as_mut().ok_or_else(|| io::Error::other("the views' file is gone"))?;
            file.seek(SeekFrom::Start(self.file_len))?;
            file.write_all(&e.pixels.rgb)?;
            let depth: Vec<u8> = e.pixels.depth.iter().flat_map(|d| d.to_le_bytes()).collect();
            file.write_all(&depth)?;
            e.offset = Some(self.file_len);
            self.file_len += (e.pixels.rgb.len() + depth.len()) as u64;
            self.stats.written += 1;
        }
        self.resident_bytes -= e.pixel_bytes();
        e.pixels = Pixels::default();
        e.resident = false;
        Ok(())
    }

    fn file_of(&self, id: u64, e: &Entry<M>) -> io::Result<(&File, u64)> {
        match (&self.file, e.offset) {
            (Some(f), Some(o)) => Ok((f, o)),
            _ => Err(io::Error::other(format!("view {id} is neither in memory nor written"))),
        }
    }

    fn read_pixels(&self, id: u64, e: &Entry<M>) -> io::Result<Pixels> {
        let (file, offset) = self.file_of(id, e)?;
        let mut rgb = vec![0u8; e.rgb_len];
        read_exact_at(file, &mut rgb, offset)?;
        let mut depth = vec![0u8; 4 * e.depth_len];
        read_exact_at(file, &mut depth, offset + e.rgb_len as u64)?;
        let depth = depth.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
        Ok(Pixels { rgb, depth })
    }
}

/// Reads `buf.len()` bytes at `offset` without moving a shared cursor, so
/// several threads read at once.
fn read_exact_at(file: &File, buf: &mut [u8], offset: u64) -> io::Result<()> {
    #[cfg(unix)]
    {
        std::os::unix::fs::FileExt::read_exact_at(file, buf, offset)
    }
    #[cfg(windows)]
    {
        let mut done = 0;
        while done < buf.len() {
            let n = std::os::windows::fs::FileExt::seek_read(file, &mut buf[done..], offset + done as u64)?;
            if n == 0 {
                return Err(io::ErrorKind::UnexpectedEof.into());
            }
            done += n;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    /// 4x2 pixels, different for every `k`.
    fn pixels(k: u64) -> Pixels {
        Pixels {
            rgb: (0..24).map(|i| (i as u64 * 7 + k) as u8).collect(),
            depth: (0..8).map(|i| i as f32 * 0.25 + k as f32).collect(),
        }
    }

    #[test]
    fn views_written_out_come_back_bit_for_bit_and_memory_stays_in_budget() {
        let per_view = pixels(0).bytes(); // 56 bytes
        let mut store = ViewStore::new(2 * per_view);
        for k in 0..5 {
            store.insert(k, k as f64, pixels(k));
            store.make_resident(&[k]).unwrap();
            assert!(store.resident_bytes <= 2 * per_view);
        }
        assert!(matches!(store.pixels(0).unwrap(), Cow::Owned(_)), "the oldest went to the file");
        *store.meta_mut(0).unwrap() = -1.0;
        // A call needing more than the budget: the first two come back,
        // the third is read from the file.
        store.make_resident(&[0, 1, 2]).unwrap();
        assert_eq!(store.resident_bytes, 2 * per_view);
        assert!(matches!(store.pixels(0).unwrap(), Cow::Borrowed(_)));
        assert!(matches!(store.pixels(2).unwrap(), Cow::Owned(_)));
        for k in 0..5 {
            let want = pixels(k);
            assert_eq!(*store.pixels(k).unwrap(), want, "view {k}");
            for p in 0..8 {
                let rgb = [want.rgb[3 * p], want.rgb[3 * p + 1], want.rgb[3 * p + 2]];
                assert_eq!(store.pixel(k, p).unwrap(), (rgb, want.depth[p]), "view {k} pixel {p}");
            }
        }
        assert_eq!(store.meta(0), Some(&-1.0), "metadata changes while the pixels are in the file");
        assert_eq!(store.meta(3), Some(&3.0));
        assert!(store.pixel(1, 8).is_err() && store.pixel(2, 8).is_err(), "past the image");
        store.make_resident(&[4]).unwrap();
        assert!(store.resident_bytes <= 2 * per_view);
        let s = store.stats();
        assert_eq!((s.written, s.read_back), (5, 3), "each view is written once, then only read back");
        assert!(s.peak_resident_bytes <= 3 * per_view, "{s:?}");
        store.remove(4);
        assert!(!store.contains(4) && store.pixels(4).is_err() && store.meta(4).is_none());
        assert_eq!(store.ids().collect::<Vec<_>>(), [0, 1, 2, 3]);
    }

    #[test]
    fn a_zero_budget_keeps_every_view_in_the_file() {
        let mut store = ViewStore::new(0);
        for k in 0..3 {
            store.insert(k, (), pixels(k));
        }
        // A view in use stays in memory for the call that asks for it...
        store.make_resident(&[2]).unwrap();
        assert_eq!(store.resident_bytes, pixels(2).bytes());
        // ...and goes to the file by the next.
        store.make_resident(&[]).unwrap();
        store.make_resident(&[0, 1, 2]).unwrap();
        assert_eq!(store.resident_bytes, 0);
        for k in 0..3 {
            assert_eq!(*store.pixels(k).unwrap(), pixels(k));
        }
        assert_eq!(store.stats().read_back, 0);
    }
}
