//! Plain CDR (XCDR1, as ROS 2's rmw layers write it) decoding of the two message types
//! `dataset import` reads: `sensor_msgs/msg/JointState` and `geometry_msgs/msg/PoseStamped`.
//!
//! The layout: a 4-byte encapsulation header (`00 00` big-endian CDR, `00 01` little-endian
//! CDR, then two option bytes), then the fields in declaration order. Every primitive is
//! aligned to its own size, counted from the first byte after the header; a string is a
//! `uint32` length that includes the terminating NUL, then the bytes; a sequence is a
//! `uint32` count, then the elements. An empty sequence of doubles adds no padding (nothing
//! is serialized after its count), as Fast-CDR and the Python `mcap-ros2-support` writer do.
//!
//! The input is untrusted: every length is checked against the bytes that are left before
//! anything is allocated, so a hostile message gives a [`CdrError`] naming the field, never
//! a panic or an allocation larger than the message itself.

use std::fmt;

/// Why a message could not be decoded: the field (`header.stamp.sec`, `name[2]`, …), the
/// byte offset in the message (header included) and the reason.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CdrError {
    pub field: String,
    pub offset: usize,
    pub reason: String,
}

impl fmt::Display for CdrError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} (byte {}): {}", self.field, self.offset, self.reason)
    }
}

impl std::error::Error for CdrError {}

/// `builtin_interfaces/msg/Time`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub struct Stamp {
    pub sec: i32,
    pub nanosec: u32,
}

impl Stamp {
    /// Nanoseconds since the epoch of the clock, exact: |sec| · 1e9 + nanosec stays far
    /// inside i64 for every i32 `sec` and u32 `nanosec`.
    pub fn nanos(self) -> i64 {
        i64::from(self.sec) * 1_000_000_000 + i64::from(self.nanosec)
    }
}

impl fmt::Display for Stamp {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}.{:09} s", self.sec, self.nanosec)
    }
}

/// `sensor_msgs/msg/JointState`.
#[derive(Debug, Clone, PartialEq)]
pub struct JointState {
    pub stamp: Stamp,
    pub frame_id: String,
    pub name: Vec<String>,
    pub position: Vec<f64>,
    pub velocity: Vec<f64>,
    pub effort: Vec<f64>,
}

/// `geometry_msgs/msg/PoseStamped`.
#[derive(Debug, Clone, PartialEq)]
pub struct PoseStamped {
    pub stamp: Stamp,
    pub frame_id: String,
    /// x, y, z.
    pub position: [f64; 3],
    /// x, y, z, w.
    pub orientation: [f64; 4],
}

/// A cursor over one CDR message.
struct Reader<'a> {
    /// The message after the 4-byte encapsulation header; alignment is relative to it.
    body: &'a [u8],
    pos: usize,
    little_endian: bool,
}

/// Bytes of the encapsulation header.
const HEADER: usize = 4;

impl<'a> Reader<'a> {
    fn new(data: &'a [u8]) -> Result<Self, CdrError> {
        if data.len() < HEADER {
            return Err(CdrError {
                field: "encapsulation header".into(),
                offset: 0,
                reason: format!("the message has {} bytes, fewer than 4", data.len()),
            });
        }
        let little_endian = match (data[0], data[1]) {
            (0x00, 0x00) => false,
            (0x00, 0x01) => true,
            (a, b) => {
                return Err(CdrError {
                    field: "encapsulation header".into(),
                    offset: 0,
                    reason: format!(
                        "representation {a:02x} {b:02x} is not plain CDR \
                         (00 00 big-endian or 00 01 little-endian)"
                    ),
                });
            }
        };
        Ok(Reader {
            body: &data[HEADER..],
            pos: 0,
            little_endian,
        })
    }

    fn error(&self, field: &str, reason: impl Into<String>) -> CdrError {
        CdrError {
            field: field.to_owned(),
            offset: self.pos + HEADER,
            reason: reason.into(),
        }
    }

    fn remaining(&self) -> usize {
        self.body.len() - self.pos
    }

    /// Skips the padding before a primitive of `size` bytes.
    fn align(&mut self, size: usize, field: &str) -> Result<(), CdrError> {
        let pad = (size - self.pos % size) % size;
        if pad > self.remaining() {
            return Err(self.error(field, "the message ends inside alignment padding"));
        }
        self.pos += pad;
        Ok(())
    }

    fn take<const N: usize>(&mut self, field: &str) -> Result<[u8; N], CdrError> {
        self.align(N, field)?;
        if self.remaining() < N {
            return Err(self.error(
                field,
                format!(
                    "the message ends: {N} bytes needed, {} left",
                    self.remaining()
                ),
            ));
        }
        let mut bytes = [0u8; N];
        bytes.copy_from_slice(&self.body[self.pos..self.pos + N]);
        self.pos += N;
        Ok(bytes)
    }

    fn u32(&mut self, field: &str) -> Result<u32, CdrError> {
        let b = self.take::<4>(field)?;
        Ok(if self.little_endian {
            u32::from_le_bytes(b)
        } else {
            u32::from_be_bytes(b)
        })
    }

    fn i32(&mut self, field: &str) -> Result<i32, CdrError> {
        let b = self.take::<4>(field)?;
        Ok(if self.little_endian {
            i32::from_le_bytes(b)
        } else {
            i32::from_be_bytes(b)
        })
    }

    fn f64(&mut self, field: &str) -> Result<f64, CdrError> {
        let b = self.take::<8>(field)?;
        Ok(if self.little_endian {
            f64::from_le_bytes(b)
        } else {
            f64::from_be_bytes(b)
        })
    }

    /// A string: the length counts the NUL, which must be there. A length of 0 (no NUL at
    /// all) is read as the empty string, which some serializers write.
    fn string(&mut self, field: &str) -> Result<String, CdrError> {
        let len = self.u32(field)? as usize;
        if len > self.remaining() {
            return Err(self.error(
                field,
                format!(
                    "string length {len} runs past the end of the message ({} bytes left)",
                    self.remaining()
                ),
            ));
        }
        if len == 0 {
            return Ok(String::new());
        }
        let bytes = &self.body[self.pos..self.pos + len];
        if bytes[len - 1] != 0 {
            return Err(self.error(field, "the string does not end with a NUL byte"));
        }
        let text = std::str::from_utf8(&bytes[..len - 1])
            .map_err(|e| self.error(field, format!("the string is not UTF-8: {e}")))?;
        if text.contains('\0') {
            return Err(self.error(field, "the string contains a NUL byte before its end"));
        }
        self.pos += len;
        Ok(text.to_owned())
    }

    /// A sequence count, checked against the bytes left: each element takes at least
    /// `min_element_bytes`, so the count can never ask for more memory than the message has.
    fn count(&mut self, field: &str, min_element_bytes: usize) -> Result<usize, CdrError> {
        let count = self.u32(field)? as usize;
        let fits = count
            .checked_mul(min_element_bytes)
            .is_some_and(|bytes| bytes <= self.remaining());
        if !fits {
            return Err(self.error(
                field,
                format!(
                    "sequence count {count} needs at least {} bytes, {} left",
                    count.saturating_mul(min_element_bytes),
                    self.remaining()
                ),
            ));
        }
        Ok(count)
    }

    fn strings(&mut self, field: &str) -> Result<Vec<String>, CdrError> {
        let count = self.count(field, 4)?;
        let mut out = Vec::with_capacity(count);
        for i in 0..count {
            out.push(self.string(&format!("{field}[{i}]"))?);
        }
        Ok(out)
    }

    fn f64s(&mut self, field: &str) -> Result<Vec<f64>, CdrError> {
        let count = self.u32(field)? as usize;
        if count == 0 {
            return Ok(Vec::new());
        }
        self.align(8, field)?;
        let fits = count
            .checked_mul(8)
            .is_some_and(|bytes| bytes <= self.remaining());
        if !fits {
            return Err(self.error(
                field,
                format!(
                    "sequence count {count} needs {} bytes, {} left",
                    count.saturating_mul(8),
                    self.remaining()
                ),
            ));
        }
        (0..count).map(|_| self.f64(field)).collect()
    }

    /// `std_msgs/msg/Header`.
    fn header(&mut self) -> Result<(Stamp, String), CdrError> {
        let sec = self.i32("header.stamp.sec")?;
        let nanosec = self.u32("header.stamp.nanosec")?;
        let frame_id = self.string("header.frame_id")?;
        Ok((Stamp { sec, nanosec }, frame_id))
    }
}

/// Decodes one CDR-encoded `sensor_msgs/msg/JointState`. Bytes after the last field
/// (serializers may pad the message to a multiple of 4) are ignored.
pub fn decode_joint_state(data: &[u8]) -> Result<JointState, CdrError> {
    let mut r = Reader::new(data)?;
    let (stamp, frame_id) = r.header()?;
    let name = r.strings("name")?;
    let position = r.f64s("position")?;
    let velocity = r.f64s("velocity")?;
    let effort = r.f64s("effort")?;
    Ok(JointState {
        stamp,
        frame_id,
        name,
        position,
        velocity,
        effort,
    })
}

/// Decodes one CDR-encoded `geometry_msgs/msg/PoseStamped`.
pub fn decode_pose_stamped(data: &[u8]) -> Result<PoseStamped, CdrError> {
    let mut r = Reader::new(data)?;
    let (stamp, frame_id) = r.header()?;
    let mut position = [0.0; 3];
    for (v, field) in
        position
            .iter_mut()
            .zip(["pose.position.x", "pose.position.y", "pose.position.z"])
    {
        *v = r.f64(field)?;
    }
    let mut orientation = [0.0; 4];
    for (v, field) in orientation.iter_mut().zip([
        "pose.orientation.x",
        "pose.orientation.y",
        "pose.orientation.z",
        "pose.orientation.w",
    ]) {
        *v = r.f64(field)?;
    }
    Ok(PoseStamped {
        stamp,
        frame_id,
        position,
        orientation,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A hand-rolled CDR writer for the tests, independent of the reader: it tracks the
    /// alignment itself and writes the padding as 0xAA so a reader that skips too little or
    /// too much reads garbage.
    struct Writer {
        out: Vec<u8>,
        le: bool,
    }

    impl Writer {
        fn new(le: bool) -> Self {
            Writer {
                out: vec![0x00, u8::from(le), 0x00, 0x00],
                le,
            }
        }
        fn pad(&mut self, n: usize) {
            while !(self.out.len() - 4).is_multiple_of(n) {
                self.out.push(0xAA);
            }
        }
        fn u32(&mut self, v: u32) {
            self.pad(4);
            let b = if self.le {
                v.to_le_bytes()
            } else {
                v.to_be_bytes()
            };
            self.out.extend_from_slice(&b);
        }
        fn f64(&mut self, v: f64) {
            self.pad(8);
            let b = if self.le {
                v.to_le_bytes()
            } else {
                v.to_be_bytes()
            };
            self.out.extend_from_slice(&b);
        }
        fn string(&mut self, s: &str) {
            self.u32(s.len() as u32 + 1);
            self.out.extend_from_slice(s.as_bytes());
            self.out.push(0);
        }
        fn f64s(&mut self, v: &[f64]) {
            self.u32(v.len() as u32);
            for &x in v {
                self.f64(x);
            }
        }
        fn joint_state(mut self, m: &JointState) -> Vec<u8> {
            self.u32(m.stamp.sec as u32);
            self.u32(m.stamp.nanosec);
            self.string(&m.frame_id);
            self.u32(m.name.len() as u32);
            for n in &m.name {
                self.string(n);
            }
            self.f64s(&m.position);
            self.f64s(&m.velocity);
            self.f64s(&m.effort);
            self.out
        }
    }

    fn sample(frame: &str, names: &[&str], p: &[f64], v: &[f64], e: &[f64]) -> JointState {
        JointState {
            stamp: Stamp {
                sec: -7,
                nanosec: 999_999_999,
            },
            frame_id: frame.into(),
            name: names.iter().map(|s| s.to_string()).collect(),
            position: p.to_vec(),
            velocity: v.to_vec(),
            effort: e.to_vec(),
        }
    }

    #[test]
    fn joint_states_round_trip_in_both_byte_orders_with_padding_and_empty_arrays() {
        let cases = [
            // frame "": the name count at 16, the position count at 28 and its doubles at 32.
            sample("", &["a"], &[1.5], &[-0.0], &[f64::MIN_POSITIVE]),
            // "abcdef" leaves the position count at 32, 8-aligned, so its doubles need 4
            // bytes of padding after it; empty, it needs none, and the velocity count is at 36.
            sample("", &["abcdef"], &[0.1], &[], &[3.0]),
            sample("", &["abcdef"], &[], &[2.0], &[]),
            sample("base", &["j1", "joint_2"], &[0.1, 0.2], &[], &[3.0, 4.0]),
            sample("x", &["shoulder"], &[], &[], &[]),
            sample("", &[], &[], &[], &[]),
            sample(
                "w",
                &["a", "bb", "ccc"],
                &[1e300, -2.5, 7.0],
                &[1.0, 2.0, 3.0],
                &[],
            ),
        ];
        for m in &cases {
            for le in [true, false] {
                let bytes = Writer::new(le).joint_state(m);
                assert_eq!(
                    &decode_joint_state(&bytes).unwrap(),
                    m,
                    "le {le}: {bytes:02x?}"
                );
            }
        }
    }

    #[test]
    fn a_known_little_endian_message_decodes_byte_for_byte() {
        // Written out by hand: stamp 1 s + 2 ns, frame "f", names ["a"], position [1.0],
        // velocity [], effort [].
        let mut b = vec![0x00, 0x01, 0x00, 0x00];
        b.extend(1i32.to_le_bytes()); // 0
        b.extend(2u32.to_le_bytes()); // 4
        b.extend(2u32.to_le_bytes()); // 8: "f\0"
        b.extend(b"f\0");
        b.extend([0, 0]); // pad to 16
        b.extend(1u32.to_le_bytes()); // 16: one name
        b.extend(2u32.to_le_bytes()); // 20
        b.extend(b"a\0");
        b.extend([0, 0]); // pad to 28
        b.extend(1u32.to_le_bytes()); // 28: one position, then 32 is 8-aligned
        b.extend(1.0f64.to_le_bytes()); // 32
        b.extend(0u32.to_le_bytes()); // 40
        b.extend(0u32.to_le_bytes()); // 44
        let m = decode_joint_state(&b).unwrap();
        assert_eq!(m.stamp, Stamp { sec: 1, nanosec: 2 });
        assert_eq!(m.stamp.nanos(), 1_000_000_002);
        assert_eq!(m.frame_id, "f");
        assert_eq!(m.name, ["a"]);
        assert_eq!(m.position, [1.0]);
        assert!(m.velocity.is_empty() && m.effort.is_empty());
    }

    #[test]
    fn truncation_at_every_byte_is_an_error_never_a_panic() {
        let m = sample(
            "frame",
            &["a", "bcd"],
            &[1.0, 2.0],
            &[3.0, 4.0],
            &[5.0, 6.0],
        );
        for le in [true, false] {
            let bytes = Writer::new(le).joint_state(&m);
            for cut in 0..bytes.len() {
                assert!(
                    decode_joint_state(&bytes[..cut]).is_err(),
                    "cut at {cut} of {}",
                    bytes.len()
                );
            }
        }
        let pose = pose_bytes(true);
        for cut in 0..pose.len() {
            assert!(decode_pose_stamped(&pose[..cut]).is_err(), "cut at {cut}");
        }
    }

    #[test]
    fn hostile_lengths_are_refused_before_allocating() {
        let m = sample("", &["a"], &[1.0], &[], &[]);
        let good = Writer::new(true).joint_state(&m);
        // Body offsets: stamp 0..8, frame_id 8..13 (padded to 16), the name count 16..20, name[0]'s
        // length 20..24 and "a\0" 24..26 (padded to 28), the position count 28..32.
        let mut b = good.clone();
        b[4 + 16..4 + 20].copy_from_slice(&u32::MAX.to_le_bytes());
        let e = decode_joint_state(&b).unwrap_err();
        assert_eq!(e.field, "name");
        assert!(e.reason.contains("sequence count 4294967295"), "{e}");
        // name[0]'s length.
        let mut b = good.clone();
        b[4 + 20..4 + 24].copy_from_slice(&0xFFFF_FFF0u32.to_le_bytes());
        let e = decode_joint_state(&b).unwrap_err();
        assert_eq!(e.field, "name[0]");
        assert!(e.reason.contains("runs past the end"), "{e}");
        // The position count.
        let mut b = good.clone();
        b[4 + 28..4 + 32].copy_from_slice(&0x2000_0000u32.to_le_bytes());
        let e = decode_joint_state(&b).unwrap_err();
        assert_eq!(e.field, "position");
        // A string without its NUL, and invalid UTF-8.
        let mut b = good.clone();
        b[4 + 25] = b'x';
        assert!(decode_joint_state(&b).unwrap_err().reason.contains("NUL"));
        let mut b = good;
        b[4 + 24] = 0xFF;
        assert!(decode_joint_state(&b).unwrap_err().reason.contains("UTF-8"));
    }

    #[test]
    fn other_representations_are_refused() {
        let mut b = Writer::new(true).joint_state(&sample("", &[], &[], &[], &[]));
        b[1] = 0x03; // PL_CDR_LE
        let e = decode_joint_state(&b).unwrap_err();
        assert!(e.to_string().contains("not plain CDR"), "{e}");
    }

    fn pose_bytes(le: bool) -> Vec<u8> {
        let mut w = Writer::new(le);
        w.u32(5);
        w.u32(6);
        w.string("map");
        for v in [
            1.0,
            -2.0,
            3.5,
            0.0,
            0.0,
            std::f64::consts::FRAC_1_SQRT_2,
            std::f64::consts::FRAC_1_SQRT_2,
        ] {
            w.f64(v);
        }
        w.out
    }

    #[test]
    fn pose_stamped_decodes_in_both_byte_orders() {
        for le in [true, false] {
            let p = decode_pose_stamped(&pose_bytes(le)).unwrap();
            assert_eq!(p.stamp, Stamp { sec: 5, nanosec: 6 });
            assert_eq!(p.frame_id, "map");
            assert_eq!(p.position, [1.0, -2.0, 3.5]);
            assert_eq!(p.orientation[3], std::f64::consts::FRAC_1_SQRT_2);
        }
        // "map\0" ends at body offset 16: x is at 16 with no padding; a 1-byte frame id
        // ends at 14 and needs 2 bytes of padding to 16.
        let mut w = Writer::new(true);
        w.u32(0);
        w.u32(0);
        w.string("m");
        assert_eq!(w.out.len() - 4, 14);
        for v in [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0] {
            w.f64(v);
        }
        let p = decode_pose_stamped(&w.out).unwrap();
        assert_eq!(p.position, [1.0, 2.0, 3.0]);
        assert_eq!(p.orientation, [4.0, 5.0, 6.0, 7.0]);
    }

    #[test]
    fn stamps_give_exact_nanoseconds_at_the_extremes() {
        let lo = Stamp {
            sec: i32::MIN,
            nanosec: 0,
        };
        let hi = Stamp {
            sec: i32::MAX,
            nanosec: u32::MAX,
        };
        assert_eq!(lo.nanos(), -2_147_483_648_000_000_000);
        assert_eq!(hi.nanos(), 2_147_483_647_000_000_000 + 4_294_967_295);
        assert_eq!(Stamp { sec: 3, nanosec: 5 }.to_string(), "3.000000005 s");
    }
}
