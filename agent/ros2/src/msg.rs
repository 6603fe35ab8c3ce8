//! The ROS 2 messages the agent reads and writes, field for field as their `.msg` files say,
//! with their CDR encoding ([`Message`]) and their definitions for type hashing
//! ([`crate::typehash`]).
//!
//! Decoding is faithful: values are not judged here (a NaN pose or a grid whose data does not
//! fill `width * height` decodes), the agent's conversions refuse them.

use crate::cdr::{CdrReader, CdrWriter};
use crate::error::CdrError;

/// A ROS 2 message with a CDR encoding.
pub trait Message: Sized {
    /// `pkg/msg/Name`.
    const TYPE_NAME: &'static str;
    /// The smallest wire size of one value, bounding sequences of it on decode.
    const MIN_WIRE_BYTES: usize;
    /// Appends the fields.
    fn write(&self, w: &mut CdrWriter) -> Result<(), CdrError>;
    /// Reads the fields.
    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError>;
}

/// The payload of `message`: encapsulation header and CDR body.
pub fn encode<M: Message>(message: &M) -> Result<Vec<u8>, CdrError> {
    let mut w = CdrWriter::new();
    message.write(&mut w)?;
    Ok(w.finish())
}

/// The message in `payload`; fails on anything but one whole, well-formed message.
pub fn decode<M: Message>(payload: &[u8]) -> Result<M, CdrError> {
    let mut r = CdrReader::new(payload)?;
    let message = M::read(&mut r)?;
    r.finish()?;
    Ok(message)
}

fn write_seq<M: Message>(w: &mut CdrWriter, items: &[M]) -> Result<(), CdrError> {
    w.len(items.len())?;
    items.iter().try_for_each(|item| item.write(w))
}

fn read_seq<M: Message>(r: &mut CdrReader<'_>) -> Result<Vec<M>, CdrError> {
    let n = r.len(M::MIN_WIRE_BYTES)?;
    // Bounded by `len`: n elements of at least MIN_WIRE_BYTES fit in what is left.
    let mut items = Vec::with_capacity(n);
    for _ in 0..n {
        items.push(M::read(r)?);
    }
    Ok(items)
}

/// `builtin_interfaces/msg/Time`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Time {
    /// Seconds.
    pub sec: i32,
    /// Nanoseconds, `0..1e9`.
    pub nanosec: u32,
}

impl Time {
    /// The time `nanos` nanoseconds after the epoch (seconds saturate at `i32`'s range).
    pub fn from_nanos(nanos: i64) -> Self {
        let sec = nanos.div_euclid(1_000_000_000);
        let nanosec = nanos.rem_euclid(1_000_000_000);
        Self {
            sec: i32::try_from(sec).unwrap_or(if sec < 0 { i32::MIN } else { i32::MAX }),
            nanosec: u32::try_from(nanosec).unwrap_or(0),
        }
    }
}

impl Message for Time {
    const TYPE_NAME: &'static str = "builtin_interfaces/msg/Time";
    const MIN_WIRE_BYTES: usize = 8;
    fn write(&self, w: &mut CdrWriter) -> Result<(), CdrError> {
        w.i32(self.sec);
        w.u32(self.nanosec);
        Ok(())
    }
    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        Ok(Self {
            sec: r.i32()?,
            nanosec: r.u32()?,
        })
    }
}

/// `std_msgs/msg/Header`.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Header {
    /// When.
    pub stamp: Time,
    /// In which frame.
    pub frame_id: String,
}

impl Message for Header {
    const TYPE_NAME: &'static str = "std_msgs/msg/Header";
    const MIN_WIRE_BYTES: usize = 12;
    fn write(&self, w: &mut CdrWriter) -> Result<(), CdrError> {
        self.stamp.write(w)?;
        w.string(&self.frame_id)
    }
    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        Ok(Self {
            stamp: Time::read(r)?,
            frame_id: r.string()?,
        })
    }
}

/// `std_msgs/msg/String` (the type hash's reference value is known for it).
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct StringMsg {
    /// The text.
    pub data: String,
}

impl Message for StringMsg {
    const TYPE_NAME: &'static str = "std_msgs/msg/String";
    const MIN_WIRE_BYTES: usize = 4;
    fn write(&self, w: &mut CdrWriter) -> Result<(), CdrError> {
        w.string(&self.data)
    }
    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        Ok(Self { data: r.string()? })
    }
}

macro_rules! xyz_message {
    ($name:ident, $type_name:literal, $doc:literal, $($field:ident),+) => {
        #[doc = $doc]
        #[derive(Debug, Clone, Copy, PartialEq, Default)]
        pub struct $name {
            $(
                #[doc = concat!("`", stringify!($field), "`.")]
                pub $field: f64,
            )+
        }

        impl Message for $name {
            const TYPE_NAME: &'static str = $type_name;
            const MIN_WIRE_BYTES: usize = 8 * [$(stringify!($field)),+].len();
            fn write(&self, w: &mut CdrWriter) -> Result<(), CdrError> {
                $(w.f64(self.$field);)+
                Ok(())
            }
            fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
                Ok(Self { $($field: r.f64()?,)+ })
            }
        }
    };
}

xyz_message!(
    Point,
    "geometry_msgs/msg/Point",
    "`geometry_msgs/msg/Point`, metres.",
    x,
    y,
    z
);
xyz_message!(
    Vector3,
    "geometry_msgs/msg/Vector3",
    "`geometry_msgs/msg/Vector3`.",
    x,
    y,
    z
);
xyz_message!(
    Quaternion,
    "geometry_msgs/msg/Quaternion",
    "`geometry_msgs/msg/Quaternion` (x, y, z, w).",
    x,
    y,
    z,
    w
);

impl Quaternion {
    /// The turn by `yaw` radians about z.
    pub fn from_yaw(yaw: f64) -> Self {
        let (s, c) = (yaw / 2.0).sin_cos();
        Self {
            x: 0.0,
            y: 0.0,
            z: s,
            w: c,
        }
    }

    /// The heading about z of this rotation's x axis, radians (roll and pitch ignored).
    pub fn yaw(&self) -> f64 {
        let Self { x, y, z, w } = *self;
        (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z))
    }
}

/// `geometry_msgs/msg/Pose`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Pose {
    /// Where.
    pub position: Point,
    /// Which way.
    pub orientation: Quaternion,
}

impl Message for Pose {
    const TYPE_NAME: &'static str = "geometry_msgs/msg/Pose";
    const MIN_WIRE_BYTES: usize = 56;
    fn write(&self, w: &mut CdrWriter) -> Result<(), CdrError> {
        self.position.write(w)?;
        self.orientation.write(w)
    }
    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        Ok(Self {
            position: Point::read(r)?,
            orientation: Quaternion::read(r)?,
        })
    }
}

/// `geometry_msgs/msg/PoseStamped`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PoseStamped {
    /// Frame and time.
    pub header: Header,
    /// The pose.
    pub pose: Pose,
}

impl Message for PoseStamped {
    const TYPE_NAME: &'static str = "geometry_msgs/msg/PoseStamped";
    const MIN_WIRE_BYTES: usize = 12 + 56;
    fn write(&self, w: &mut CdrWriter) -> Result<(), CdrError> {
        self.header.write(w)?;
        self.pose.write(w)
    }
    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        Ok(Self {
            header: Header::read(r)?,
            pose: Pose::read(r)?,
        })
    }
}

/// `geometry_msgs/msg/PoseArray`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PoseArray {
    /// Frame and time.
    pub header: Header,
    /// The poses.
    pub poses: Vec<Pose>,
}

impl Message for PoseArray {
    const TYPE_NAME: &'static str = "geometry_msgs/msg/PoseArray";
    const MIN_WIRE_BYTES: usize = 12 + 4;
    fn write(&self, w: &mut CdrWriter) -> Result<(), CdrError> {
        self.header.write(w)?;
        write_seq(w, &self.poses)
    }
    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        Ok(Self {
            header: Header::read(r)?,
            poses: read_seq(r)?,
        })
    }
}

/// `geometry_msgs/msg/Transform`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Transform {
    /// Translation, metres.
    pub translation: Vector3,
    /// Rotation.
    pub rotation: Quaternion,
}

impl Message for Transform {
    const TYPE_NAME: &'static str = "geometry_msgs/msg/Transform";
    const MIN_WIRE_BYTES: usize = 56;
    fn write(&self, w: &mut CdrWriter) -> Result<(), CdrError> {
        self.translation.write(w)?;
        self.rotation.write(w)
    }
    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        Ok(Self {
            translation: Vector3::read(r)?,
            rotation: Quaternion::read(r)?,
        })
    }
}

/// `geometry_msgs/msg/TransformStamped`: `header.frame_id` is the parent, `child_frame_id`
/// the child; `transform` takes child points into the parent.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct TransformStamped {
    /// Parent frame and time.
    pub header: Header,
    /// Child frame.
    pub child_frame_id: String,
    /// `parent_from_child`.
    pub transform: Transform,
}

impl Message for TransformStamped {
    const TYPE_NAME: &'static str = "geometry_msgs/msg/TransformStamped";
    const MIN_WIRE_BYTES: usize = 12 + 4 + 56;
    fn write(&self, w: &mut CdrWriter) -> Result<(), CdrError> {
        self.header.write(w)?;
        w.string(&self.child_frame_id)?;
        self.transform.write(w)
    }
    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        Ok(Self {
            header: Header::read(r)?,
            child_frame_id: r.string()?,
            transform: Transform::read(r)?,
        })
    }
}

/// `tf2_msgs/msg/TFMessage`, what `/tf` and `/tf_static` carry.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct TfMessage {
    /// The transforms.
    pub transforms: Vec<TransformStamped>,
}

impl Message for TfMessage {
    const TYPE_NAME: &'static str = "tf2_msgs/msg/TFMessage";
    const MIN_WIRE_BYTES: usize = 4;
    fn write(&self, w: &mut CdrWriter) -> Result<(), CdrError> {
        write_seq(w, &self.transforms)
    }
    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        Ok(Self {
            transforms: read_seq(r)?,
        })
    }
}

/// `nav_msgs/msg/MapMetaData`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct MapMetaData {
    /// When the map was loaded.
    pub map_load_time: Time,
    /// Metres per cell.
    pub resolution: f32,
    /// Columns.
    pub width: u32,
    /// Rows.
    pub height: u32,
    /// `map_from_grid`: the pose of cell (0, 0)'s corner.
    pub origin: Pose,
}

impl Message for MapMetaData {
    const TYPE_NAME: &'static str = "nav_msgs/msg/MapMetaData";
    const MIN_WIRE_BYTES: usize = 8 + 12 + 56;
    fn write(&self, w: &mut CdrWriter) -> Result<(), CdrError> {
        self.map_load_time.write(w)?;
        w.f32(self.resolution);
        w.u32(self.width);
        w.u32(self.height);
        self.origin.write(w)
    }
    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        Ok(Self {
            map_load_time: Time::read(r)?,
            resolution: r.f32()?,
            width: r.u32()?,
            height: r.u32()?,
            origin: Pose::read(r)?,
        })
    }
}

/// `nav_msgs/msg/OccupancyGrid`: row-major from the origin, `-1` unknown, `0..=100`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct OccupancyGrid {
    /// Frame and time.
    pub header: Header,
    /// Geometry.
    pub info: MapMetaData,
    /// Cells.
    pub data: Vec<i8>,
}

impl Message for OccupancyGrid {
    const TYPE_NAME: &'static str = "nav_msgs/msg/OccupancyGrid";
    const MIN_WIRE_BYTES: usize = 12 + 76 + 4;
    fn write(&self, w: &mut CdrWriter) -> Result<(), CdrError> {
        self.header.write(w)?;
        self.info.write(w)?;
        w.i8_seq(&self.data)
    }
    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        Ok(Self {
            header: Header::read(r)?,
            info: MapMetaData::read(r)?,
            data: r.i8_seq()?,
        })
    }
}

/// Encodes a grid with its buffer sized once (a 4000 × 4000 map is 16 MB).
pub fn encode_grid(grid: &OccupancyGrid) -> Result<Vec<u8>, CdrError> {
    let mut w = CdrWriter::with_capacity(grid.data.len() + 128 + grid.header.frame_id.len());
    grid.write(&mut w)?;
    Ok(w.finish())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quaternion_yaw_round_trips() {
        for yaw in [-3.0, -1.0, 0.0, 0.5, 3.1] {
            assert!((Quaternion::from_yaw(yaw).yaw() - yaw).abs() < 1e-12);
        }
    }

    #[test]
    fn time_splits_nanoseconds() {
        assert_eq!(Time::from_nanos(i64::MAX).sec, i32::MAX);
        assert_eq!(
            Time::from_nanos(1_700_000_000_123_456_789),
            Time {
                sec: 1_700_000_000,
                nanosec: 123_456_789
            }
        );
        assert_eq!(Time::from_nanos(5_000_000_001), Time { sec: 5, nanosec: 1 });
    }

    #[test]
    fn every_minimum_wire_size_is_a_lower_bound() {
        fn check<M: Message + Default>() {
            let bytes = encode(&M::default()).unwrap();
            assert!(
                bytes.len() - 4 >= M::MIN_WIRE_BYTES,
                "{}: {} < {}",
                M::TYPE_NAME,
                bytes.len() - 4,
                M::MIN_WIRE_BYTES
            );
        }
        check::<Time>();
        check::<Header>();
        check::<Pose>();
        check::<PoseStamped>();
        check::<PoseArray>();
        check::<TransformStamped>();
        check::<TfMessage>();
        check::<MapMetaData>();
        check::<OccupancyGrid>();
    }
}
