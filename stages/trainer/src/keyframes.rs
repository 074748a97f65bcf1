//! The training keyframes' pixels within a byte budget.
//!
//! A long run keeps thousands of keyframes (2.15 MB each at 640x480), so
//! their pixels cannot all stay in memory. [`ViewStore`] keeps the most
//! recently trained on up to `budget` bytes and writes the others, once
//! each (pixels never change; poses stay in memory), to an unnamed
//! temporary file, from which an iteration that needs one reads it back
//! first. An iteration's own views always stay, so memory is bounded by
//! the budget or by one iteration's views, whichever is larger. The data
//! read back is the data written: results do not depend on the budget.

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

#[derive(Debug)]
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

    /// The keyframe, when its pixels are in memory (after [`ViewStore::make_resident`]).
    pub fn view(&self, keyframe: u64) -> Option<&KeyframeView> {
        self.entries.get(&keyframe).filter(|e| e.resident).map(|e| &e.view)
    }

    /// Brings `keyframes` into memory, then writes out the least recently
    /// used others while the pixels in memory exceed the budget.
    pub fn make_resident(&mut self, keyframes: &[u64]) -> io::Result<()> {
        self.tick += 1;
        for &k in keyframes {
            let Some(e) = self.entries.get_mut(&k) else { continue };
            e.last_use = self.tick;
            if !e.resident {
                let file = self.file.as_mut().ok_or_else(|| io::Error::other("the keyframe file is gone"))?;
                read_back(file, e)?;
                self.resident_bytes += e.view.pixel_bytes();
                self.stats.read_back += 1;
            }
        }
        self.stats.peak_resident_bytes = self.stats.peak_resident_bytes.max(self.resident_bytes);
        while self.resident_bytes > self.budget {
            let oldest = self
                .entries
                .iter()
                .filter(|(_, e)| e.resident && e.last_use < self.tick)
                .min_by_key(|(&k, e)| (e.last_use, k))
                .map(|(&k, _)| k);
            let Some(k) = oldest else { break };
            self.write_out(k)?;
        }
        Ok(())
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

fn read_back(file: &mut File, e: &mut Entry) -> io::Result<()> {
    use std::io::Read;
    let offset = e.offset.ok_or_else(|| io::Error::other("a keyframe neither in memory nor written"))?;
    file.seek(SeekFrom::Start(offset))?;
    let mut rgb = vec![0u8; e.rgb_len];
    file.read_exact(&mut rgb)?;
    let mut depth = vec![0u8; 4 * e.depth_len];
    file.read_exact(&mut depth)?;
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
        assert!(store.view(0).is_none(), "the oldest went to the file");
        store.set_pose(0, Pose::new(glam::DQuat::IDENTITY, glam::DVec3::new(1.0, 2.0, 3.0)));
        // An iteration needing more than the budget keeps all of its views.
        store.make_resident(&[0, 1, 2]).unwrap();
        assert_eq!(store.resident_bytes, 3 * per_view);
        for k in 0..3 {
            let mut want = view(k);
            if k == 0 {
                want.pose = Pose::new(glam::DQuat::IDENTITY, glam::DVec3::new(1.0, 2.0, 3.0));
            }
            assert_eq!(store.view(k), Some(&want), "keyframe {k}");
        }
        store.make_resident(&[4]).unwrap();
        assert!(store.resident_bytes <= 2 * per_view);
        let s = store.stats();
        assert_eq!((s.written, s.read_back), (5, 4), "each view is written once, then only read back");
        assert_eq!(s.peak_resident_bytes, 5 * per_view, "0, 1, 2 read back before 3 and 4 went out");
        store.remove(4);
        assert!(!store.contains(4));
    }
}
