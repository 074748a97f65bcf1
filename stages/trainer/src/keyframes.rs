//! The training keyframes' pixels within a byte budget.
//!
//! A long run keeps thousands of keyframes (2.15 MB each at 640x480), so
//! their pixels cannot all stay in memory. [`ViewStore`] keeps the most
//! recently trained on up to `budget` bytes and writes the others, once
//! each (pixels never change; poses stay in memory), to an unnamed
//! temporary file. An iteration brings the views it trains on back into
//! memory while they fit the budget, and reads the pixels of the rest from
//! the file ray by ray (the OS's page cache, not this process, holds them),
//! so memory stays within the budget however long the stream. The data read
//! back is the data written: results do not depend on the budget.

use newton_geom::{Camera, Pose};
use std::collections::BTreeMap;
use std::fs::File;
use std::io::{self, Seek, SeekFrom, Write};

/// One training keyframe: what its rays are drawn from.
#[derive(Debug, Clone, PartialEq)]
pub struct KeyframeView {
    pub frame_index: u64,
    pub camera: Camera,
    /// Current world_from_camera.
    pub pose: Pose,
    /// RGB8, row-major.
    pub rgb: Vec<u8>,
    /// z-depth (m), 0 where unmeasured.
    pub depth: Vec<f32>,
}

impl KeyframeView {
    fn pixel_bytes(&self) -> usize {
        self.rgb.len() + 4 * self.depth.len()
    }
}

#[derive(Debug, Clone)]
struct Entry {
    /// Pixels empty while written out.
    view: KeyframeView,
    resident: bool,
    /// Where the pixels are in the file, once written (rgb, then depth).
    offset: Option<u64>,
    /// Pixel counts, to read them back.
    rgb_len: usize,
    depth_len: usize,
    last_use: u64,
}

/// What the store did, for the trainer's log.
#[derive(Debug, Default, Clone, Copy, PartialEq)]
pub struct StoreStats {
    pub written: u64,
    pub read_back: u64,
    pub peak_resident_bytes: usize,
}

/// Training keyframes by id; see the module docs.
#[derive(Debug)]
pub struct ViewStore {
    entries: BTreeMap<u64, Entry>,
    budget: usize,
    resident_bytes: usize,
    tick: u64,
    file: Option<File>,
    file_len: u64,
    stats: StoreStats,
}

impl ViewStore {
    /// A store keeping up to `budget` bytes of pixels in memory.
    pub fn new(budget: usize) -> ViewStore {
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

    pub fn insert(&mut self, keyframe: u64, view: KeyframeView) {
        self.remove(keyframe);
        let bytes = view.pixel_bytes();
        let (rgb_len, depth_len) = (view.rgb.len(), view.depth.len());
        self.resident_bytes += bytes;
        self.stats.peak_resident_bytes = self.stats.peak_resident_bytes.max(self.resident_bytes);
        let entry = Entry { view, resident: true, offset: None, rgb_len, depth_len, last_use: self.tick };
        self.entries.insert(keyframe, entry);
    }

    pub fn remove(&mut self, keyframe: u64) {
        if let Some(e) = self.entries.remove(&keyframe) {
            if e.resident {
                self.resident_bytes -= e.view.pixel_bytes();
            }
        }
    }

    pub fn contains(&self, keyframe: u64) -> bool {
        self.entries.contains_key(&keyframe)
    }

    /// Moves a keyframe (a pose update), whether or not its pixels are in memory.
    pub fn set_pose(&mut self, keyframe: u64, pose: Pose) {
        if let Some(e) = self.entries.get_mut(&keyframe) {
            e.view.pose = pose;
        }
    }

    /// The keyframe: camera and pose always, pixels only while in memory
    /// (else empty: read them with [`ViewStore::pixel`]).
    pub fn view(&self, keyframe: u64) -> Option<&KeyframeView> {
        self.entries.get(&keyframe).map(|e| &e.view)
    }

    /// The training keyframes, in id order.
    pub fn keyframes(&self) -> impl Iterator<Item = u64> + '_ {
        self.entries.keys().copied()
    }

    /// A copy of `keyframe`'s pixels (colour, depth), from memory or read
    /// back from the file: a checkpoint's, the same whatever the budget.
    pub fn pixels(&self, keyframe: u64) -> io::Result<(Vec<u8>, Vec<f32>)> {
        let e = self.entries.get(&keyframe).ok_or_else(|| io::Error::other(format!("no keyframe {keyframe}")))?;
        if e.resident {
            return Ok((e.view.rgb.clone(), e.view.depth.clone()));
        }
        let mut e = Entry { view: e.view.clone(), ..*e };
        let file = self.file.as_ref().ok_or_else(|| io::Error::other("the keyframe file is gone"))?;
        read_back(file, &mut e)?;
        Ok((e.view.rgb, e.view.depth))
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// Pixel `p` of `keyframe` (colour, depth in metres), from memory or
    /// from the file.
    pub fn pixel(&self, keyframe: u64, p: usize) -> io::Result<([u8; 3], f32)> {
        let e = self.entries.get(&keyframe).ok_or_else(|| io::Error::other(format!("no keyframe {keyframe}")))?;
        if e.resident {
            let v = &e.view;
            let rgb = v.rgb.get(3 * p..3 * p + 3).ok_or_else(|| io::Error::other("pixel out of the image"))?;
            return Ok(([rgb[0], rgb[1], rgb[2]], v.depth.get(p).copied().unwrap_or(0.0)));
        }
        let (file, offset) = match (&self.file, e.offset) {
            (Some(f), Some(o)) => (f, o),
            _ => return Err(io::Error::other(format!("keyframe {keyframe} is neither in memory nor written"))),
        };
        if 3 * p + 3 > e.rgb_len || p >= e.depth_len {
            return Err(io::Error::other("pixel out of the image"));
        }
        let (mut rgb, mut depth) = ([0u8; 3], [0u8; 4]);
        read_exact_at(file, &mut rgb, offset + 3 * p as u64)?;
        read_exact_at(file, &mut depth, offset + (e.rgb_len + 4 * p) as u64)?;
        Ok((rgb, f32::from_le_bytes(depth)))
    }

    /// Brings `keyframes` (an iteration's views, most wanted first) into
    /// memory while they fit the budget, making room by writing out the
    /// least recently used others; the rest stay in the file.
    pub fn make_resident(&mut self, keyframes: &[u64]) -> io::Result<()> {
        self.tick += 1;
        for &k in keyframes {
            if let Some(e) = self.entries.get_mut(&k) {
                e.last_use = self.tick;
            }
        }
        for &k in keyframes {
            let Some(bytes) = self.entries.get(&k).filter(|e| !e.resident).map(|e| e.rgb_len + 4 * e.depth_len) else {
                continue;
            };
            while self.resident_bytes + bytes > self.budget {
                let Some(old) = self.least_recently_used() else { break };
                self.write_out(old)?;
            }
            if self.resident_bytes + bytes <= self.budget {
                let (Some(file), Some(e)) = (self.file.as_ref(), self.entries.get_mut(&k)) else { continue };
                read_back(file, e)?;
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

    /// The resident view used longest ago, not by the current iteration.
    fn least_recently_used(&self) -> Option<u64> {
        self.entries
            .iter()
            .filter(|(_, e)| e.resident && e.last_use < self.tick)
            .min_by_key(|(&k, e)| (e.last_use, k))
            .map(|(&k, _)| k)
    }

    fn write_out(&mut self, keyframe: u64) -> io::Result<()> {
        let Some(e) = self.entries.get_mut(&keyframe) else { return Ok(()) };
        if e.offset.is_none() {
            if self.file.is_none() {
                self.file = Some(tempfile::tempfile()?);
            }
            let file = self.file.as_mut().ok_or_else(|| io::Error::other("the keyframe file is gone"))?;
            file.seek(SeekFrom::Start(self.file_len))?;
            file.write_all(&e.view.rgb)?;
            let depth: Vec<u8> = e.view.depth.iter().flat_map(|d| d.to_le_bytes()).collect();
            file.write_all(&depth)?;
            e.offset = Some(self.file_len);
            self.file_len += (e.view.rgb.len() + depth.len()) as u64;
            self.stats.written += 1;
        }
        self.resident_bytes -= e.view.pixel_bytes();
        e.view.rgb = Vec::new();
        e.view.depth = Vec::new();
        e.resident = false;
        Ok(())
    }

    pub fn stats(&self) -> StoreStats {
        self.stats
    }
}

/// Reads `buf.len()` bytes at `offset` without moving a shared cursor, so
/// iterations on several threads read at once.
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

fn read_back(file: &File, e: &mut Entry) -> io::Result<()> {
    let offset = e.offset.ok_or_else(|| io::Error::other("a keyframe neither in memory nor written"))?;
    let mut rgb = vec![0u8; e.rgb_len];
    read_exact_at(file, &mut rgb, offset)?;
    let mut depth = vec![0u8; 4 * e.depth_len];
    read_exact_at(file, &mut depth, offset + e.rgb_len as u64)?;
    e.view.rgb = rgb;
    e.view.depth = depth.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
    e.resident = true;
    Ok(())
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    fn view(k: u64) -> KeyframeView {
        let camera = Camera { width: 4, height: 2, fx: 2.0, fy: 2.0, cx: 2.0, cy: 1.0 };
        KeyframeView {
            frame_index: k,
            camera,
            pose: Pose::default(),
            rgb: (0..24).map(|i| (i as u64 * 7 + k) as u8).collect(),
            depth: (0..8).map(|i| i as f32 * 0.25 + k as f32).collect(),
        }
    }

    #[test]
    fn views_written_out_come_back_bit_for_bit_and_memory_stays_in_budget() {
        let per_view = view(0).pixel_bytes(); // 56 bytes
        let mut store = ViewStore::new(2 * per_view);
        for k in 0..5 {
            store.insert(k, view(k));
            store.make_resident(&[k]).unwrap();
            assert!(store.resident_bytes <= 2 * per_view);
        }
        assert!(store.view(0).unwrap().rgb.is_empty(), "the oldest went to the file");
        let moved = Pose::new(glam::DQuat::IDENTITY, glam::DVec3::new(1.0, 2.0, 3.0));
        store.set_pose(0, moved);
        // An iteration needing more than the budget: the first two come
        // back, the third is read pixel by pixel from the file.
        store.make_resident(&[0, 1, 2]).unwrap();
        assert_eq!(store.resident_bytes, 2 * per_view);
        assert!(store.view(2).unwrap().rgb.is_empty());
        for k in 0..5 {
            let want = view(k);
            for p in 0..8 {
                let rgb = [want.rgb[3 * p], want.rgb[3 * p + 1], want.rgb[3 * p + 2]];
                assert_eq!(store.pixel(k, p).unwrap(), (rgb, want.depth[p]), "keyframe {k} pixel {p}");
            }
        }
        assert_eq!(store.view(0).unwrap().pose, moved);
        assert_eq!(store.view(1).unwrap(), &view(1));
        assert!(store.pixel(1, 8).is_err() && store.pixel(2, 8).is_err(), "past the image");
        store.make_resident(&[4]).unwrap();
        assert!(store.resident_bytes <= 2 * per_view);
        let s = store.stats();
        assert_eq!((s.written, s.read_back), (5, 3), "each view is written once, then only read back");
        assert!(s.peak_resident_bytes <= 3 * per_view, "{s:?}");
        store.remove(4);
        assert!(!store.contains(4));
    }
}
