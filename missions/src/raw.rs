//! The lossless wire form of a mission item, and conversions to and from the `mavlink` types.

// Legacy MISSION_ITEM is deprecated in MAVLink but still sent by pymavlink's mavwp; we accept it.
#[allow(deprecated)]
use mavlink::dialects::common::{
    MISSION_ITEM_DATA, MISSION_ITEM_INT_DATA, MavCmd, MavFrame, MavMissionType,
};
use mavlink::{MavlinkVersion, MessageData};
use serde::{Deserialize, Serialize};

/// Which of the three plans a message or item belongs to (MAVLink `MAV_MISSION_TYPE`).
///
/// `MAV_MISSION_TYPE_ALL` is not a plan of its own; it is only meaningful in
/// `MISSION_CLEAR_ALL`, so it has no variant here (see [`MissionType::from_mav`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MissionType {
    /// Navigation and action items (`MAV_MISSION_TYPE_MISSION`, 0).
    Mission,
    /// Geofence items (`MAV_MISSION_TYPE_FENCE`, 1).
    Fence,
    /// Rally points (`MAV_MISSION_TYPE_RALLY`, 2).
    Rally,
}

impl MissionType {
    /// All three plan types, in wire order.
    pub const ALL: [MissionType; 3] =
        [MissionType::Mission, MissionType::Fence, MissionType::Rally];

    /// The plan type of a wire value; `None` for `MAV_MISSION_TYPE_ALL`.
    pub fn from_mav(t: MavMissionType) -> Option<Self> {
        match t {
            MavMissionType::MAV_MISSION_TYPE_MISSION => Some(Self::Mission),
            MavMissionType::MAV_MISSION_TYPE_FENCE => Some(Self::Fence),
            MavMissionType::MAV_MISSION_TYPE_RALLY => Some(Self::Rally),
            MavMissionType::MAV_MISSION_TYPE_ALL => None,
        }
    }

    /// The wire value.
    pub fn to_mav(self) -> MavMissionType {
        match self {
            Self::Mission => MavMissionType::MAV_MISSION_TYPE_MISSION,
            Self::Fence => MavMissionType::MAV_MISSION_TYPE_FENCE,
            Self::Rally => MavMissionType::MAV_MISSION_TYPE_RALLY,
        }
    }

    /// Index 0, 1, 2 (the wire value), for per-type tables.
    pub fn index(self) -> usize {
        match self {
            Self::Mission => 0,
            Self::Fence => 1,
            Self::Rally => 2,
        }
    }
}

impl From<MissionType> for MavMissionType {
    fn from(t: MissionType) -> Self {
        t.to_mav()
    }
}

/// `MAV_MISSION_TYPE_ALL` has no [`MissionType`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
#[error("MAV_MISSION_TYPE_ALL is not a single plan type")]
pub struct MissionTypeAll;

impl TryFrom<MavMissionType> for MissionType {
    type Error = MissionTypeAll;
    fn try_from(t: MavMissionType) -> Result<Self, Self::Error> {
        Self::from_mav(t).ok_or(MissionTypeAll)
    }
}

/// The content of one `MISSION_ITEM_INT`, kept exactly as it travels (the state store and the
/// download path use this form, so a plan comes back to the GCS bit for bit as it was sent).
///
/// Equality is bitwise on the floats (NaN equals NaN, 0.0 differs from -0.0), so it answers
/// "would this go out on the wire identically".
///
/// `frame` and `command` are the raw `MAV_FRAME` / `MAV_CMD` numbers, so values the common dialect
/// does not know (from a file) survive until validation rejects them. `x`/`y` are degE7 in global
/// frames, metres x 1e4 in local frames, and unscaled in `MAV_FRAME_MISSION`. `z` is metres
/// (altitude, or down in local NED). By MAVLink convention `i32::MAX` in `x`/`y` means "not set".
#[derive(Clone, Copy, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawItem {
    /// Sequence number, 0-based.
    pub seq: u16,
    /// `MAV_FRAME` value.
    pub frame: u8,
    /// `MAV_CMD` value.
    pub command: u16,
    /// The `current` flag (QGroundControl sets it on seq 0).
    pub current: bool,
    /// Continue to the next item when this one completes.
    pub autocontinue: bool,
    /// `param1`..`param4`, command specific; NaN is a meaningful value for some commands
    /// (serialized exactly: `null` for NaN, `"inf"`/`"-inf"` for infinities).
    #[serde(with = "exact_f32::array")]
    pub params: [f32; 4],
    /// `param5`: latitude degE7, local x metres x 1e4, or a raw integer.
    pub x: i32,
    /// `param6`: longitude degE7, local y metres x 1e4, or a raw integer.
    pub y: i32,
    /// `param7`: altitude or local z, metres.
    #[serde(with = "exact_f32::scalar")]
    pub z: f32,
    /// The plan this item belongs to.
    pub mission_type: MissionType,
}

/// Serde helpers that keep every `f32` bit for bit, although JSON has no NaN or infinity:
///
/// | value | serialized as |
/// |---|---|
/// | finite | a number (the shortest decimal that reads back to the same `f32`) |
/// | NaN (the canonical `f32::NAN`) | `null`, as in QGroundControl's `.plan` |
/// | +inf, -inf | the strings `"inf"`, `"-inf"` |
/// | any other NaN | the string `"nan:0xXXXXXXXX"` with its bits |
///
/// Files written before infinities were kept (`null` for NaN and for both infinities) read back
/// as NaN, as they always did.
pub(crate) mod exact_f32 {
    use serde::de::{self, Deserializer, Visitor};
    use serde::{Deserialize, Serialize, Serializer};

    /// The JSON form of one float.
    #[derive(Serialize)]
    #[serde(untagged)]
    enum Repr {
        Number(f32),
        Null(Option<f32>),
        Text(String),
    }

    fn repr(v: f32) -> Repr {
        if v.is_finite() {
            Repr::Number(v)
        } else if v.to_bits() == f32::NAN.to_bits() {
            Repr::Null(None)
        } else if v == f32::INFINITY {
            Repr::Text("inf".into())
        } else if v == f32::NEG_INFINITY {
            Repr::Text("-inf".into())
        } else {
            Repr::Text(format!("nan:0x{:08x}", v.to_bits()))
        }
    }

    fn parse(text: &str) -> Option<f32> {
        match text {
            "inf" => Some(f32::INFINITY),
            "-inf" => Some(f32::NEG_INFINITY),
            "nan" => Some(f32::NAN),
            _ => text
                .strip_prefix("nan:0x")
                .and_then(|hex| u32::from_str_radix(hex, 16).ok())
                .map(f32::from_bits)
                .filter(|v| v.is_nan()),
        }
    }

    /// One float as the table above says.
    #[derive(Clone, Copy, Debug)]
    pub struct Exact(pub f32);

    impl Serialize for Exact {
        fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
            repr(self.0).serialize(s)
        }
    }

    struct ExactVisitor;

    impl<'de> Visitor<'de> for ExactVisitor {
        type Value = f32;
        fn expecting(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
            f.write_str("a number, null (NaN), \"inf\", \"-inf\" or \"nan:0x<bits>\"")
        }
        fn visit_f64<E: de::Error>(self, v: f64) -> Result<f32, E> {
            Ok(v as f32)
        }
        fn visit_i64<E: de::Error>(self, v: i64) -> Result<f32, E> {
            Ok(v as f32)
        }
        fn visit_u64<E: de::Error>(self, v: u64) -> Result<f32, E> {
            Ok(v as f32)
        }
        fn visit_unit<E: de::Error>(self) -> Result<f32, E> {
            Ok(f32::NAN)
        }
        fn visit_none<E: de::Error>(self) -> Result<f32, E> {
            Ok(f32::NAN)
        }
        fn visit_some<D: Deserializer<'de>>(self, d: D) -> Result<f32, D::Error> {
            d.deserialize_any(ExactVisitor)
        }
        fn visit_str<E: de::Error>(self, v: &str) -> Result<f32, E> {
            parse(v).ok_or_else(|| E::invalid_value(de::Unexpected::Str(v), &self))
        }
    }

    impl<'de> Deserialize<'de> for Exact {
        fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
            d.deserialize_any(ExactVisitor).map(Exact)
        }
    }

    /// For one `f32` (`#[serde(with = "exact_f32::scalar")]`).
    pub mod scalar {
        use super::*;
        /// Serializes `v` exactly.
        pub fn serialize<S: Serializer>(v: &f32, s: S) -> Result<S::Ok, S::Error> {
            Exact(*v).serialize(s)
        }
        /// Reads what [`serialize`] wrote (and `null` as NaN).
        pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f32, D::Error> {
            Exact::deserialize(d).map(|e| e.0)
        }
    }

    /// For `[f32; 4]` (`#[serde(with = "exact_f32::array")]`).
    pub mod array {
        use super::*;
        /// Serializes every element exactly.
        pub fn serialize<S: Serializer>(v: &[f32; 4], s: S) -> Result<S::Ok, S::Error> {
            v.map(Exact).serialize(s)
        }
        /// Reads what [`serialize`] wrote (and `null` as NaN).
        pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<[f32; 4], D::Error> {
            <[Exact; 4]>::deserialize(d).map(|a| a.map(|e| e.0))
        }
    }
}

impl PartialEq for RawItem {
    fn eq(&self, other: &Self) -> bool {
        self.seq == other.seq
            && self.frame == other.frame
            && self.command == other.command
            && self.current == other.current
            && self.autocontinue == other.autocontinue
            && self.params.map(f32::to_bits) == other.params.map(f32::to_bits)
            && self.x == other.x
            && self.y == other.y
            && self.z.to_bits() == other.z.to_bits()
            && self.mission_type == other.mission_type
    }
}

impl Eq for RawItem {}

/// Frames whose `x`/`y` are latitude/longitude (degE7 in integer fields).
pub(crate) fn is_global_frame(frame: u8) -> bool {
    matches!(frame, 0 | 3 | 5 | 6 | 10 | 11)
}

/// Frame number of `MAV_FRAME_MISSION`: x/y are not positions.
pub(crate) const FRAME_MISSION: u8 = 2;

/// How a frame scales float `x`/`y` into the integer fields: degE7 for global frames, unscaled
/// for `MAV_FRAME_MISSION`, metres x 1e4 for everything else (local frames).
fn xy_scale(frame: u8) -> f64 {
    if is_global_frame(frame) {
        1e7
    } else if frame == FRAME_MISSION {
        1.0
    } else {
        1e4
    }
}

/// A float `x`/`y` (degrees, metres, or a raw value, as in `MISSION_ITEM`, `.plan` and WPL) in
/// the integer wire form of `frame`. Non-finite values become `i32::MAX` ("not set");
/// out-of-range values saturate.
pub(crate) fn xy_to_wire(frame: u8, v: f64) -> i32 {
    if !v.is_finite() {
        return i32::MAX;
    }
    let scaled = (v * xy_scale(frame)).round();
    // Saturating cast; `i32::MAX` itself stays reserved for "not set".
    scaled.clamp(f64::from(i32::MIN), f64::from(i32::MAX - 1)) as i32
}

/// The float form of an integer `x`/`y`; `None` for `i32::MAX` ("not set").
pub(crate) fn xy_from_wire(frame: u8, v: i32) -> Option<f64> {
    (v != i32::MAX).then(|| f64::from(v) / xy_scale(frame))
}

impl RawItem {
    /// The item carried by a `MISSION_ITEM_INT`.
    ///
    /// `MAV_MISSION_TYPE_ALL` (never valid on an item) is read as [`MissionType::Mission`];
    /// [`crate::MissionServer`] checks the message's type before it gets here.
    pub fn from_item_int(m: &MISSION_ITEM_INT_DATA) -> Self {
        Self {
            seq: m.seq,
            frame: m.frame as u8,
            command: m.command as u16,
            current: m.current != 0,
            autocontinue: m.autocontinue != 0,
            params: [m.param1, m.param2, m.param3, m.param4],
            x: m.x,
            y: m.y,
            z: m.z,
            mission_type: MissionType::from_mav(m.mission_type).unwrap_or(MissionType::Mission),
        }
    }

    /// The item carried by a legacy float `MISSION_ITEM` (as pymavlink's `mavwp` sends).
    /// (An f32 latitude/longitude resolves about 1e-6 to 1e-5 degrees, up to a metre: the
    /// reason the message is deprecated.)
    ///
    /// Global frames: degrees become degE7. Local frames: metres become metres x 1e4.
    /// `MAV_FRAME_MISSION`: rounded, unscaled. NaN `x`/`y` become `i32::MAX` ("not set").
    #[allow(deprecated)] // accepting the legacy message is the point
    pub fn from_item(m: &MISSION_ITEM_DATA) -> Self {
        let frame = m.frame as u8;
        Self {
            seq: m.seq,
            frame,
            command: m.command as u16,
            current: m.current != 0,
            autocontinue: m.autocontinue != 0,
            params: [m.param1, m.param2, m.param3, m.param4],
            x: xy_to_wire(frame, f64::from(m.x)),
            y: xy_to_wire(frame, f64::from(m.y)),
            z: m.z,
            mission_type: MissionType::from_mav(m.mission_type).unwrap_or(MissionType::Mission),
        }
    }

    /// The `MISSION_ITEM_INT` for this item, addressed to `target_system`/`target_component`.
    ///
    /// Known limitation: the `mavlink` crate's typed message cannot carry a `command` or `frame`
    /// the common dialect does not define. Such values (which validation never lets into a
    /// stored plan) are sent as `MAV_CMD_NAV_WAYPOINT` / `MAV_FRAME_GLOBAL`; use
    /// [`RawItem::try_to_item_int`] to detect them.
    pub fn to_item_int(&self, target_system: u8, target_component: u8) -> MISSION_ITEM_INT_DATA {
        let command = mav_cmd(self.command).unwrap_or(MavCmd::MAV_CMD_NAV_WAYPOINT);
        let frame = mav_frame(self.frame).unwrap_or(MavFrame::MAV_FRAME_GLOBAL);
        self.build(target_system, target_component, command, frame)
    }

    /// Like [`RawItem::to_item_int`], but refuses values the common dialect cannot express.
    pub fn try_to_item_int(
        &self,
        target_system: u8,
        target_component: u8,
    ) -> Result<MISSION_ITEM_INT_DATA, UnknownEnumValue> {
        let command = mav_cmd(self.command).ok_or(UnknownEnumValue::Command(self.command))?;
        let frame = mav_frame(self.frame).ok_or(UnknownEnumValue::Frame(self.frame))?;
        Ok(self.build(target_system, target_component, command, frame))
    }

    fn build(
        &self,
        target_system: u8,
        target_component: u8,
        command: MavCmd,
        frame: MavFrame,
    ) -> MISSION_ITEM_INT_DATA {
        MISSION_ITEM_INT_DATA {
            param1: self.params[0],
            param2: self.params[1],
            param3: self.params[2],
            param4: self.params[3],
            x: self.x,
            y: self.y,
            z: self.z,
            seq: self.seq,
            command,
            target_system,
            target_component,
            frame,
            current: u8::from(self.current),
            autocontinue: u8::from(self.autocontinue),
            mission_type: self.mission_type.to_mav(),
        }
    }
}

/// A raw value the common dialect has no name for.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum UnknownEnumValue {
    /// `MAV_CMD` value not in the common dialect.
    #[error("MAV_CMD {0} is not in the MAVLink common dialect")]
    Command(u16),
    /// `MAV_FRAME` value not in the common dialect.
    #[error("MAV_FRAME {0} is not in the MAVLink common dialect")]
    Frame(u8),
}

// The generated enums implement `num_traits::FromPrimitive`, which this crate cannot name without
// another dependency, so a number is turned into an enum the way the wire does it: by decoding a
// MISSION_ITEM_INT payload that carries it. Offsets follow MAVLink's size-sorted field order.
const PAYLOAD_LEN: usize = 38;
const COMMAND_OFFSET: usize = 30;
const FRAME_OFFSET: usize = 34;

fn decode_payload(payload: &[u8; PAYLOAD_LEN]) -> Option<MISSION_ITEM_INT_DATA> {
    MISSION_ITEM_INT_DATA::deser(MavlinkVersion::V2, payload).ok()
}

/// The typed `MavCmd` for a raw number, if the common dialect defines it.
pub fn mav_cmd(command: u16) -> Option<MavCmd> {
    let mut payload = [0u8; PAYLOAD_LEN];
    payload[COMMAND_OFFSET..COMMAND_OFFSET + 2].copy_from_slice(&command.to_le_bytes());
    decode_payload(&payload).map(|m| m.command)
}

/// The typed `MavFrame` for a raw number, if the common dialect defines it.
pub fn mav_frame(frame: u8) -> Option<MavFrame> {
    let mut payload = [0u8; PAYLOAD_LEN];
    payload[COMMAND_OFFSET..COMMAND_OFFSET + 2].copy_from_slice(&16u16.to_le_bytes());
    payload[FRAME_OFFSET] = frame;
    decode_payload(&payload).map(|m| m.frame)
}

#[cfg(test)]
#[allow(deprecated)] // the legacy MISSION_ITEM form is converted both ways here
mod tests {
    use super::*;

    #[test]
    fn enum_lookup_round_trips() {
        for cmd in [16u16, 17, 19, 20, 21, 22, 115, 177, 178, 5001, 5004, 5100] {
            let typed = mav_cmd(cmd).expect("known command");
            assert_eq!(typed as u16, cmd);
        }
        for frame in 0u8..=21 {
            let typed = mav_frame(frame).expect("known frame");
            assert_eq!(typed as u8, frame);
        }
        assert_eq!(mav_cmd(0xFFFE), None);
        assert_eq!(mav_frame(200), None);
    }

    #[test]
    fn item_int_round_trip_is_lossless() {
        let raw = RawItem {
            seq: 7,
            frame: 3,
            command: 16,
            current: false,
            autocontinue: true,
            params: [1.5, f32::NAN, 0.0, -90.0],
            x: 337_771_000,
            y: -843_980_000,
            z: 1.8,
            mission_type: MissionType::Mission,
        };
        let wire = raw.to_item_int(1, 1);
        assert_eq!(wire.target_system, 1);
        let back = RawItem::from_item_int(&wire);
        assert_eq!(back.seq, raw.seq);
        assert_eq!((back.x, back.y, back.z), (raw.x, raw.y, raw.z));
        assert!(back.params[1].is_nan());
        assert_eq!(back.params[3], -90.0);
    }

    #[test]
    fn serde_json_keeps_nan() {
        let raw = RawItem {
            seq: 1,
            frame: 3,
            command: 16,
            current: false,
            autocontinue: true,
            params: [0.0, f32::NAN, 0.1, f32::NAN],
            x: 1,
            y: 2,
            z: f32::NAN,
            mission_type: MissionType::Fence,
        };
        let json = serde_json::to_string(&raw).expect("serializes");
        assert!(json.contains("null"), "{json}");
        let back: RawItem = serde_json::from_str(&json).expect("deserializes");
        assert_eq!(back, raw);
    }

    #[test]
    fn serde_json_keeps_every_float_bit_for_bit() {
        let specials = [
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::NAN,
            -f32::NAN,
            f32::from_bits(0x7fc0_0001),
            -0.0,
            f32::MIN_POSITIVE,
            f32::MAX,
            1e-45,
        ];
        let mut state = 0x2545_f491_u32;
        let random = std::iter::from_fn(|| {
            // xorshift32: arbitrary bit patterns, NaN payloads and subnormals included.
            state ^= state << 13;
            state ^= state >> 17;
            state ^= state << 5;
            Some(f32::from_bits(state))
        });
        for v in specials.into_iter().chain(random.take(20_000)) {
            let raw = RawItem {
                seq: 0,
                frame: 1,
                command: 16,
                current: false,
                autocontinue: true,
                params: [v, 0.0, v, 1.0],
                x: 0,
                y: 0,
                z: v,
                mission_type: MissionType::Mission,
            };
            let json = serde_json::to_string(&raw).expect("serializes");
            let back: RawItem = serde_json::from_str(&json).expect("deserializes");
            assert_eq!(back, raw, "{v:?} ({:#010x}) as {json}", v.to_bits());
        }
        let json = serde_json::to_string(&RawItem {
            params: [f32::INFINITY, f32::NEG_INFINITY, f32::NAN, 0.5],
            ..RawItem::from_item_int(&MISSION_ITEM_INT_DATA::default())
        })
        .expect("serializes");
        assert!(
            json.contains(r#""params":["inf","-inf",null,0.5]"#),
            "{json}"
        );
    }

    #[test]
    fn old_files_with_null_for_non_finite_values_still_read_as_nan() {
        let old = r#"{"seq":0,"frame":1,"command":16,"current":true,"autocontinue":true,
            "params":[null,0.25,null,null],"x":1,"y":2,"z":null,"mission_type":"mission"}"#;
        let raw: RawItem = serde_json::from_str(old).expect("old form");
        assert!(raw.params[0].is_nan() && raw.z.is_nan());
        assert_eq!(raw.params[1], 0.25);
        let bad = old.replace("0.25", r#""infinity""#);
        let err = serde_json::from_str::<RawItem>(&bad).expect_err("not a float");
        assert!(err.to_string().contains("infinity"), "{err}");
    }

    #[test]
    fn unknown_command_is_reported() {
        let raw = RawItem {
            seq: 0,
            frame: 3,
            command: 31_999,
            current: true,
            autocontinue: true,
            params: [0.0; 4],
            x: 0,
            y: 0,
            z: 0.0,
            mission_type: MissionType::Mission,
        };
        assert_eq!(
            raw.try_to_item_int(1, 1),
            Err(UnknownEnumValue::Command(31_999))
        );
    }

    #[test]
    fn legacy_float_item_scaling() {
        let mut m = MISSION_ITEM_DATA {
            x: 33.777_1,
            y: -84.398,
            z: 1.8,
            seq: 2,
            command: MavCmd::MAV_CMD_NAV_WAYPOINT,
            frame: MavFrame::MAV_FRAME_GLOBAL_RELATIVE_ALT,
            autocontinue: 1,
            ..Default::default()
        };
        let raw = RawItem::from_item(&m);
        // f32 degrees resolve only ~8e-6 deg (under a metre) here: the legacy message's limit.
        assert!((raw.x - 337_771_000).abs() <= 40, "{}", raw.x);
        assert!((raw.y + 843_980_000).abs() <= 80, "{}", raw.y);
        m.frame = MavFrame::MAV_FRAME_LOCAL_NED;
        m.x = 1.25;
        m.y = -0.5;
        let raw = RawItem::from_item(&m);
        assert_eq!((raw.x, raw.y), (12_500, -5_000));
        m.frame = MavFrame::MAV_FRAME_MISSION;
        m.x = 3.0;
        m.y = f32::NAN;
        let raw = RawItem::from_item(&m);
        assert_eq!((raw.x, raw.y), (3, i32::MAX));
    }
}
