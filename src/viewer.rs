//! What a viewer sees of a run: Foxglove messages derived from ours.
//!
//! Our messages are protobuf that Foxglove and Rerun can list but not draw.
//! [`ViewerMessages`] turns them, one at a time and in the order they were
//! published, into well-known schemas: each frame's colour and depth as
//! `foxglove.RawImage` (when the run did not publish those mirrors itself),
//! each render with the held-out frame it is compared with, the tracked
//! camera and every keyframe pose (when made and after each pose update) as
//! `foxglove.FrameTransform` (child `camera`, the images' frame, or
//! `tracked_camera` beside it when ingest places `camera` by ground truth).
//! Every model, at each model's creation, as a `foxglove.SceneUpdate` of all
//! models so far (`allocator/scene`): a sphere of the allocator's creation
//! distance around its anchor keyframe, locked to that keyframe's frame so
//! that a loop closure moves it with its keyframe. The viewer's copy of a recording (`newton
//! export --foxglove`) and the live view (`--view`) both use it, so a file
//! and a live run look the same.

use anyhow::{Context, Result};
use foxglove::schemas::{Color, KeyValuePair, SceneEntity, SceneUpdate, SpherePrimitive, TextPrimitive, Timestamp};
use foxglove::Encode;
use newton_dataflow::Envelope;
use newton_msgs::foxglove_msgs as fgm;
use newton_msgs::{pb, topics, Topic};
use std::borrow::Cow;
use std::collections::{BTreeMap, VecDeque};

/// Frames kept until the tracker says which are keyframes (the tracker is a
/// few frames behind ingest at most in lockstep; in live mode a frame it
/// skips is never a keyframe).
const RECENT_FRAMES: usize = 64;
/// Held-out frames kept to show beside their renders; the oldest go first
/// (their renders are then shown alone).
const MAX_TRUTH_BYTES: usize = 256 << 20;

/// The tracked camera's frame when ingest places `camera` by ground truth.
pub const TRACKED_CAMERA_FRAME: &str = "tracked_camera";

/// One derived message.
pub struct Derived {
    pub topic: Topic,
    pub seq: u64,
    pub stamp_ns: u64,
    pub payload: Vec<u8>,
}

/// A frame's colour, kept for the renders of its view.
struct Colour {
    camera: pb::Camera,
    rgb: Vec<u8>,
}

/// The converter; see the module documentation.
pub struct ViewerMessages {
    frame_images: bool,
    recent: VecDeque<(u64, Colour)>,
    /// Keyframes' colour, from the keyframe until its assignment says it is
    /// held out (kept) or trained on (dropped).
    truth: BTreeMap<u64, Colour>,
    truth_bytes: usize,
    /// Whether ingest publishes ground-truth poses (on the `camera` frame).
    ground_truth: bool,
    /// The allocator's `d_th`: the radius of a model's sphere.
    model_radius_m: f64,
    /// Every model's entity so far: each update carries them all, so a
    /// viewer that connects late still sees the whole map.
    models: Vec<SceneEntity>,
    seqs: BTreeMap<Topic, u64>,
}

impl ViewerMessages {
    /// `frame_images`: derive `ingest/image` and `ingest/depth` from each
    /// frame (off when the run publishes them, `stages.ingest.foxglove_images`).
    /// `model_radius_m`: the allocator's `d_th`, drawn as each model's sphere.
    pub fn new(frame_images: bool, model_radius_m: f64) -> ViewerMessages {
        ViewerMessages {
            frame_images,
            recent: VecDeque::new(),
            truth: BTreeMap::new(),
            truth_bytes: 0,
            ground_truth: false,
            model_radius_m,
            models: Vec::new(),
            seqs: BTreeMap::new(),
        }
    }

    /// The messages derived from `m` (often none).
    pub fn derive(&mut self, m: &Envelope) -> Result<Vec<Derived>> {
        let mut out = Vec::new();
        if let Some(f) = m.read(topics::INGEST_FRAMES)? {
            let camera = f.camera.unwrap_or_default();
            if self.frame_images {
                let colour = fgm::color_image(m.stamp_ns, &camera, &f.rgb);
                let metres = newton_msgs::codec::depth_to_bytes(&newton_msgs::codec::frame_depth(&f));
                let depth = fgm::depth_image(m.stamp_ns, &camera, &metres);
                for (topic, image) in [(topics::INGEST_IMAGE, colour), (topics::INGEST_DEPTH, depth)] {
                    out.push(Derived {
                        topic: topic.topic(),
                        seq: m.seq,
                        stamp_ns: m.stamp_ns,
                        payload: newton_msgs::encode(&image),
                    });
                }
            }
            if self.recent.len() == RECENT_FRAMES {
                self.recent.pop_front();
            }
            self.recent.push_back((m.seq, Colour { camera, rgb: f.rgb }));
        } else if let Some(k) = m.read(topics::TRACKER_KEYFRAME)?.or(m.read(topics::EXTERNAL_KEYFRAME)?) {
            if let Some(pose) = &k.pose {
                let transform = fgm::frame_transform(m.stamp_ns, &keyframe_frame(k.keyframe_id), pose);
                out.push(self.next(topics::VIEW_KEYFRAMES, m.stamp_ns, newton_msgs::encode(&transform)));
            }
            if let Some(i) = self.recent.iter().position(|(seq, _)| *seq == k.frame_seq) {
                if let Some((_, colour)) = self.recent.remove(i) {
                    self.keep_truth(k.keyframe_id, colour);
                }
            }
        } else if let Some(a) = m.read(topics::ALLOCATOR_ASSIGNMENT)? {
            if a.role != pb::ViewRole::Test as i32 {
                if let Some(c) = self.truth.remove(&a.keyframe_id) {
                    self.truth_bytes -= c.rgb.len();
                }
            }
        } else if let Some(snapshot) = m.read(topics::TRACKER_POSES)?.or(m.read(topics::EXTERNAL_POSES)?) {
            for kp in &snapshot.poses {
                let Some(pose) = &kp.pose else { continue };
                let transform = fgm::frame_transform(m.stamp_ns, &keyframe_frame(kp.keyframe_id), pose);
                out.push(self.next(topics::VIEW_KEYFRAMES, m.stamp_ns, newton_msgs::encode(&transform)));
            }
        } else if m.topic.is(topics::TRACKER_CAMERA) {
            let p = <newton_msgs::foxglove::PoseInFrame as prost::Message>::decode(&m.payload[..])
                .with_context(|| format!("{} seq {}: not a foxglove.PoseInFrame", m.topic.name(), m.seq))?;
            if let Some(pose) = p.pose {
                let (position, rotation) = (pose.position.unwrap_or_default(), pose.orientation.unwrap_or_default());
                let pose = pb::Pose {
                    tx: position.x,
                    ty: position.y,
                    tz: position.z,
                    qx: rotation.x,
                    qy: rotation.y,
                    qz: rotation.z,
                    qw: rotation.w,
                };
                // The images' frame `camera` is placed by the ground truth
                // where the data set has one; the estimate is drawn beside it.
                let child = if self.ground_truth { TRACKED_CAMERA_FRAME } else { fgm::CAMERA_FRAME };
                let transform = fgm::frame_transform(m.stamp_ns, child, &pose);
                out.push(self.next(topics::VIEW_CAMERA, m.stamp_ns, newton_msgs::encode(&transform)));
            }
        } else if let Some(created) = m.read(topics::ALLOCATOR_MODELS)? {
            self.models.push(model_entity(&created, m.stamp_ns, self.model_radius_m));
            let update = SceneUpdate { deletions: Vec::new(), entities: self.models.clone() };
            out.push(self.next(topics::VIEW_SCENE, m.stamp_ns, prost::Message::encode_to_vec(&update)));
        } else if m.topic.is(topics::INGEST_GT_POSE) {
            self.ground_truth = true;
        } else if let Some(v) = m.read(topics::RENDERER_VIEW)? {
            let camera = v.camera.unwrap_or_default();
            let colour = fgm::color_image(m.stamp_ns, &camera, &v.rgb);
            let depth = fgm::depth_image(m.stamp_ns, &camera, &v.depth);
            out.push(self.next(topics::VIEW_RENDER_IMAGE, m.stamp_ns, newton_msgs::encode(&colour)));
            out.push(self.next(topics::VIEW_RENDER_DEPTH, m.stamp_ns, newton_msgs::encode(&depth)));
            if let Some(truth) = self.truth.get(&v.keyframe_id) {
                let image = fgm::color_image(m.stamp_ns, &truth.camera, &truth.rgb);
                out.push(self.next(topics::VIEW_RENDER_TRUTH, m.stamp_ns, newton_msgs::encode(&image)));
            }
        }
        Ok(out)
    }

    fn keep_truth(&mut self, keyframe: u64, colour: Colour) {
        self.truth_bytes += colour.rgb.len();
        if let Some(old) = self.truth.insert(keyframe, colour) {
            self.truth_bytes -= old.rgb.len();
        }
        while self.truth_bytes > MAX_TRUTH_BYTES {
            let Some((_, c)) = self.truth.pop_first() else { break };
            self.truth_bytes -= c.rgb.len();
        }
    }

    fn next(&mut self, topic: Topic, stamp_ns: u64, payload: Vec<u8>) -> Derived {
        let seq = self.seqs.entry(topic).or_insert(0);
        *seq += 1;
        Derived { topic, seq: *seq - 1, stamp_ns, payload }
    }
}

/// The descriptor (FileDescriptorSet) of a derived topic's schema: ours, or
/// Foxglove's for `foxglove.SceneUpdate`, which we encode with its types.
pub fn schema_data(topic: Topic) -> Cow<'static, [u8]> {
    match SceneUpdate::get_schema() {
        Some(s) if s.name == topic.schema => s.data,
        _ => Cow::Borrowed(newton_msgs::file_descriptor_set()),
    }
}

/// The schemas of [`schema_data`] that are not ours, by name (for an MCAP writer).
pub fn foreign_schemas() -> BTreeMap<&'static str, Vec<u8>> {
    let scene = topics::VIEW_SCENE;
    BTreeMap::from([(scene.schema, schema_data(scene).into_owned())])
}

/// The transform frame of a keyframe (`keyframe_<id>`).
pub fn keyframe_frame(keyframe: u64) -> String {
    format!("keyframe_{keyframe}")
}

/// A model as a scene entity: a translucent sphere of `radius` around its
/// anchor keyframe and its id as a label, in the anchor's frame.
fn model_entity(m: &pb::ModelCreated, stamp_ns: u64, radius: f64) -> SceneEntity {
    let timestamp = Timestamp::new_checked((stamp_ns / 1_000_000_000) as u32, (stamp_ns % 1_000_000_000) as u32);
    let identity = || foxglove::schemas::Pose {
        position: Some(foxglove::schemas::Vector3 { x: 0.0, y: 0.0, z: 0.0 }),
        orientation: Some(foxglove::schemas::Quaternion { x: 0.0, y: 0.0, z: 0.0, w: 1.0 }),
    };
    // Models cycle through six hues so neighbours differ.
    let hue = (m.model_id % 6) as f64 / 6.0;
    let channel = |offset: f64| (0.5 + 0.5 * (std::f64::consts::TAU * (hue + offset)).cos()).clamp(0.0, 1.0);
    let color = Color { r: channel(0.0), g: channel(1.0 / 3.0), b: channel(2.0 / 3.0), a: 0.25 };
    let mut metadata = vec![KeyValuePair { key: "anchor_keyframe".into(), value: m.anchor_keyframe_id.to_string() }];
    if m.has_propagation_source {
        metadata.push(KeyValuePair { key: "propagated_from".into(), value: format!("model {}", m.propagation_source) });
    }
    SceneEntity {
        timestamp,
        frame_id: keyframe_frame(m.anchor_keyframe_id),
        id: format!("model_{}", m.model_id),
        lifetime: None,
        frame_locked: true,
        metadata,
        spheres: vec![SpherePrimitive {
            pose: Some(identity()),
            size: Some(foxglove::schemas::Vector3 { x: 2.0 * radius, y: 2.0 * radius, z: 2.0 * radius }),
            color: Some(color),
        }],
        texts: vec![TextPrimitive {
            pose: Some(identity()),
            billboard: true,
            font_size: 14.0,
            scale_invariant: true,
            color: Some(Color { a: 1.0, ..color }),
            text: format!("model {}", m.model_id),
        }],
        ..Default::default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn env(topic: Topic, seq: u64, msg: &impl prost::Message) -> Envelope {
        Envelope { topic, seq, stamp_ns: 1_000 + seq, payload: newton_msgs::encode(msg).into() }
    }

    fn frame(seq: u64, shade: u8) -> Envelope {
        let camera = pb::Camera { width: 2, height: 1, fx: 1.0, fy: 1.0, cx: 1.0, cy: 0.5 };
        let f = pb::RgbdFrame {
            header: header(),
            camera: Some(camera),
            rgb: vec![shade; 6],
            depth: vec![0; 8],
            ..Default::default()
        };
        env(topics::INGEST_FRAMES.topic(), seq, &f)
    }

    fn decode_image(d: &Derived) -> newton_msgs::foxglove::RawImage {
        prost::Message::decode(&d.payload[..]).unwrap()
    }

    fn header() -> Option<pb::Header> {
        Some(pb::Header { schema_version: newton_msgs::SCHEMA_VERSION, ..Default::default() })
    }

    #[test]
    fn a_render_of_a_held_out_view_comes_with_its_frame_and_a_trained_one_alone() {
        let mut v = ViewerMessages::new(false, 0.5);
        for (seq, shade) in [(0, 10), (1, 20), (2, 30)] {
            assert!(v.derive(&frame(seq, shade)).unwrap().is_empty(), "no mirrors when the run has its own");
        }
        let pose = pb::Pose { qw: 1.0, ..Default::default() };
        for (kf, frame_seq) in [(0, 0), (1, 2)] {
            let k =
                pb::Keyframe { header: header(), keyframe_id: kf, frame_seq, pose: Some(pose), ..Default::default() };
            let d = v.derive(&env(topics::TRACKER_KEYFRAME.topic(), kf, &k)).unwrap();
            assert_eq!(d.len(), 1);
            assert_eq!(d[0].topic, topics::VIEW_KEYFRAMES);
        }
        let test =
            pb::Assignment { header: header(), keyframe_id: 1, role: pb::ViewRole::Test as i32, ..Default::default() };
        let train =
            pb::Assignment { header: header(), keyframe_id: 0, role: pb::ViewRole::Train as i32, ..Default::default() };
        v.derive(&env(topics::ALLOCATOR_ASSIGNMENT.topic(), 0, &train)).unwrap();
        v.derive(&env(topics::ALLOCATOR_ASSIGNMENT.topic(), 1, &test)).unwrap();
        let render = |kf| pb::RenderedView {
            header: header(),
            keyframe_id: kf,
            camera: Some(pb::Camera { width: 2, height: 1, ..Default::default() }),
            rgb: vec![99; 6],
            depth: vec![0; 8],
            ..Default::default()
        };
        let d = v.derive(&env(topics::RENDERER_VIEW.topic(), 0, &render(1))).unwrap();
        let names: Vec<Topic> = d.iter().map(|d| d.topic).collect();
        assert_eq!(names, [topics::VIEW_RENDER_IMAGE, topics::VIEW_RENDER_DEPTH, topics::VIEW_RENDER_TRUTH]);
        assert_eq!(decode_image(&d[0]).data, vec![99; 6]);
        assert_eq!(decode_image(&d[2]).data, vec![30; 6], "the truth is keyframe 1's frame (seq 2)");
        assert_eq!(d[2].stamp_ns, d[0].stamp_ns);
        let d = v.derive(&env(topics::RENDERER_VIEW.topic(), 1, &render(0))).unwrap();
        assert_eq!(d.len(), 2, "a trained view has no held-out frame to show");
        assert_eq!((d[0].seq, d[1].seq), (1, 1));
    }

    #[test]
    fn frames_become_mirrors_and_the_camera_a_transform() {
        let mut v = ViewerMessages::new(true, 0.5);
        let d = v.derive(&frame(7, 5)).unwrap();
        assert_eq!(
            d.iter().map(|d| (d.topic, d.seq)).collect::<Vec<_>>(),
            [(topics::INGEST_IMAGE.topic(), 7), (topics::INGEST_DEPTH.topic(), 7)]
        );
        assert_eq!(decode_image(&d[0]).encoding, "rgb8");
        let pose = pb::Pose { tx: 1.0, ty: 2.0, tz: 3.0, qw: 1.0, ..Default::default() };
        let camera = fgm::pose_in_world(5, &pose);
        let d = v.derive(&env(topics::TRACKER_CAMERA.topic(), 0, &camera)).unwrap();
        let t: newton_msgs::foxglove::FrameTransform = prost::Message::decode(&d[0].payload[..]).unwrap();
        assert_eq!((d[0].topic, t.child_frame_id.as_str()), (topics::VIEW_CAMERA, fgm::CAMERA_FRAME));
        assert_eq!(t.translation.map(|v| (v.x, v.y, v.z)), Some((1.0, 2.0, 3.0)));
        let truth = fgm::frame_transform(5, fgm::CAMERA_FRAME, &pose);
        assert!(v.derive(&env(topics::INGEST_GT_POSE.topic(), 1, &truth)).unwrap().is_empty());
        let d = v.derive(&env(topics::TRACKER_CAMERA.topic(), 1, &camera)).unwrap();
        let t: newton_msgs::foxglove::FrameTransform = prost::Message::decode(&d[0].payload[..]).unwrap();
        assert_eq!(t.child_frame_id, TRACKED_CAMERA_FRAME, "beside the ground truth's camera, not in its place");
    }

    #[test]
    fn a_model_is_a_sphere_locked_to_its_anchor_keyframe() {
        let m = pb::ModelCreated { model_id: 3, anchor_keyframe_id: 17, ..Default::default() };
        let e = model_entity(&m, 2_500_000_000, 0.4);
        assert_eq!((e.id.as_str(), e.frame_id.as_str(), e.frame_locked), ("model_3", "keyframe_17", true));
        assert_eq!(e.spheres[0].size.map(|s| s.x), Some(0.8));
        assert_eq!(e.timestamp.map(|t| (t.sec(), t.nsec())), Some((2, 500_000_000)));
        assert_eq!(e.texts[0].text, "model 3");
    }
}
