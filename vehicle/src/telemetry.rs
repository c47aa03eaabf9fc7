//! Telemetry schedule: which message is due when. Rates are per message id and can be
//! changed at run time (MAV_CMD_SET_MESSAGE_INTERVAL).

use std::collections::BTreeMap;
use std::time::Duration;

/// Message ids the schedule knows about.
pub mod ids {
    /// HEARTBEAT.
    pub const HEARTBEAT: u32 = 0;
    /// SYS_STATUS.
    pub const SYS_STATUS: u32 = 1;
    /// ATTITUDE.
    pub const ATTITUDE: u32 = 30;
    /// LOCAL_POSITION_NED.
    pub const LOCAL_POSITION_NED: u32 = 32;
    /// GLOBAL_POSITION_INT.
    pub const GLOBAL_POSITION_INT: u32 = 33;
    /// MISSION_CURRENT.
    pub const MISSION_CURRENT: u32 = 42;
    /// DISTANCE_SENSOR.
    pub const DISTANCE_SENSOR: u32 = 132;
    /// BATTERY_STATUS.
    pub const BATTERY_STATUS: u32 = 147;
    /// AUTOPILOT_VERSION.
    pub const AUTOPILOT_VERSION: u32 = 148;
    /// EXTENDED_SYS_STATE.
    pub const EXTENDED_SYS_STATE: u32 = 245;
    /// HOME_POSITION.
    pub const HOME_POSITION: u32 = 242;
    /// GPS_GLOBAL_ORIGIN.
    pub const GPS_GLOBAL_ORIGIN: u32 = 49;
    /// AVAILABLE_MODES.
    pub const AVAILABLE_MODES: u32 = 435;
    /// CURRENT_MODE.
    pub const CURRENT_MODE: u32 = 436;
    /// NAMED_VALUE_FLOAT (`LOC_LAT_MS`: localization latency).
    pub const NAMED_VALUE_FLOAT: u32 = 251;
}

#[derive(Clone, Copy, Debug)]
struct Entry {
    default: Option<Duration>,
    /// As asked for (default or MAV_CMD_SET_MESSAGE_INTERVAL); produced at
    /// [`Entry::effective`].
    interval: Option<Duration>,
    next: Duration,
    /// The longest interval a request may set (HEARTBEAT: 1 s, and it cannot be turned off).
    slowest: Option<Duration>,
    /// The shortest interval it can be produced at (a request for more is granted this).
    fastest: Duration,
}

/// The shortest interval a message is streamed at unless [`Schedule::set_fastest`] says
/// otherwise: the control period (30 Hz). Telemetry is produced once per control step, so a
/// faster request is granted at this rate and MAV_CMD_GET_MESSAGE_INTERVAL says so. ATTITUDE
/// goes out with the gondola's IMU samples where there are any: its limit is their period.
pub const FASTEST_INTERVAL: Duration = Duration::from_nanos(33_333_333);

impl Entry {
    /// The interval it goes out at: as asked for, but no faster than it can be produced.
    fn effective(&self) -> Option<Duration> {
        self.interval.map(|i| i.max(self.fastest))
    }
}

/// Why MAV_CMD_SET_MESSAGE_INTERVAL was refused.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum IntervalError {
    /// Not a message this vehicle streams.
    #[error("message {0} is not streamed")]
    Unknown(u32),
    /// HEARTBEAT cannot be turned off or slowed below 1 Hz.
    #[error("message {id} cannot be slower than {slowest_us} us")]
    TooSlow {
        /// The message.
        id: u32,
        /// The longest interval allowed, us.
        slowest_us: u64,
    },
    /// A negative interval other than -1.
    #[error("interval {0} us is not valid")]
    Invalid(i64),
}

/// Per-message intervals and due times.
#[derive(Clone, Debug)]
pub struct Schedule {
    entries: BTreeMap<u32, Entry>,
}

/// Pose-rate messages are not scheduled here: they go out with every pose update, capped by
/// their interval.
impl Schedule {
    /// The default rates: HEARTBEAT, SYS_STATUS, BATTERY_STATUS, MISSION_CURRENT,
    /// EXTENDED_SYS_STATE, NAMED_VALUE_FLOAT (where there is a value) 1 Hz; GLOBAL_POSITION_INT 10 Hz; DISTANCE_SENSOR 10 Hz; HOME_POSITION
    /// and GPS_GLOBAL_ORIGIN 0.2 Hz; LOCAL_POSITION_NED / ATTITUDE at the pose rate.
    pub fn new(pose_interval: Duration) -> Self {
        let mut entries = BTreeMap::new();
        let mut add = |id: u32, every: Option<Duration>| {
            entries.insert(
                id,
                Entry {
                    default: every,
                    interval: every,
                    next: Duration::ZERO,
                    slowest: (id == ids::HEARTBEAT).then_some(Duration::from_secs(1)),
                    fastest: FASTEST_INTERVAL,
                },
            );
        };
        let s = Duration::from_secs(1);
        add(ids::HEARTBEAT, Some(s));
        add(ids::SYS_STATUS, Some(s));
        add(ids::BATTERY_STATUS, Some(s));
        add(ids::MISSION_CURRENT, Some(s));
        add(ids::EXTENDED_SYS_STATE, Some(s));
        add(ids::CURRENT_MODE, Some(s));
        add(ids::NAMED_VALUE_FLOAT, Some(s));
        add(ids::GLOBAL_POSITION_INT, Some(Duration::from_millis(100)));
        add(ids::DISTANCE_SENSOR, Some(Duration::from_millis(100)));
        add(ids::HOME_POSITION, Some(Duration::from_secs(5)));
        add(ids::GPS_GLOBAL_ORIGIN, Some(Duration::from_secs(5)));
        add(ids::LOCAL_POSITION_NED, Some(pose_interval));
        add(ids::ATTITUDE, Some(pose_interval));
        Self { entries }
    }

    /// Is `id` due at `now`? If so, books its next slot.
    pub fn take_due(&mut self, id: u32, now: Duration) -> bool {
        let Some(e) = self.entries.get_mut(&id) else {
            return false;
        };
        let Some(interval) = e.effective() else {
            return false;
        };
        // A slightly early update (jitter of the caller's loop) still counts as on time; the
        // nominal phase is kept, so the tolerance never accumulates into a higher rate.
        let tolerance = if interval > Duration::from_millis(5) {
            Duration::from_millis(2)
        } else {
            Duration::ZERO
        };
        if now + tolerance < e.next {
            return false;
        }
        // After a long gap, restart the phase instead of bursting.
        e.next = if now > e.next + interval {
            now + interval
        } else {
            e.next + interval
        };
        true
    }

    /// The earliest due time of any scheduled message.
    pub fn next_due(&self) -> Option<Duration> {
        self.entries
            .values()
            .filter(|e| e.effective().is_some())
            .map(|e| e.next)
            .min()
    }

    /// Sets the shortest interval `id` can be produced at (ATTITUDE: the IMU's sample period
    /// once samples arrive, the control period again when they stop). The requested interval
    /// is kept; it goes out no faster than this, and GET_MESSAGE_INTERVAL says so.
    pub fn set_fastest(&mut self, id: u32, fastest: Duration) {
        if let Some(e) = self.entries.get_mut(&id) {
            e.fastest = fastest;
        }
    }

    /// The shortest interval `id` can be produced at now (`None` if unknown).
    pub fn fastest(&self, id: u32) -> Option<Duration> {
        self.entries.get(&id).map(|e| e.fastest)
    }

    /// MAV_CMD_SET_MESSAGE_INTERVAL: `interval_us` -1 disables, 0 restores the default,
    /// otherwise the interval in microseconds, raised to the message's fastest (see
    /// [`Schedule::set_fastest`]; [`FASTEST_INTERVAL`] unless set). Returns the
    /// interval granted (`None`: disabled). HEARTBEAT cannot be disabled or set slower than
    /// 1 s.
    pub fn set_interval(
        &mut self,
        id: u32,
        interval_us: i64,
        now: Duration,
    ) -> Result<Option<Duration>, IntervalError> {
        let e = self
            .entries
            .get_mut(&id)
            .ok_or(IntervalError::Unknown(id))?;
        let interval = match interval_us {
            -1 => None,
            0 => e.default,
            us if us > 0 => Some(Duration::from_micros(us as u64)),
            us => return Err(IntervalError::Invalid(us)),
        };
        if let Some(slowest) = e.slowest
            && interval.is_none_or(|i| i > slowest)
        {
            return Err(IntervalError::TooSlow {
                id,
                slowest_us: slowest.as_micros() as u64,
            });
        }
        e.interval = interval;
        e.next = now;
        Ok(e.effective())
    }

    /// The interval `id` goes out at (MAV_CMD_GET_MESSAGE_INTERVAL), `None` if
    /// disabled/unknown.
    pub fn interval(&self, id: u32) -> Option<Duration> {
        self.entries.get(&id).and_then(|e| e.effective())
    }

    /// Forces `id` to be sent at the next opportunity (on change, e.g. MISSION_CURRENT).
    pub fn trigger(&mut self, id: u32, now: Duration) {
        if let Some(e) = self.entries.get_mut(&id) {
            e.next = now;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rates_are_kept_and_changeable() {
        let mut s = Schedule::new(Duration::from_millis(33));
        let mut sent = 0;
        for ms in (0..10_000).step_by(10) {
            if s.take_due(ids::HEARTBEAT, Duration::from_millis(ms)) {
                sent += 1;
            }
        }
        assert_eq!(sent, 10);
        assert!(
            s.set_interval(ids::HEARTBEAT, 200_000, Duration::from_secs(10))
                .is_ok()
        );
        let mut sent = 0;
        for ms in (10_000..11_000).step_by(10) {
            if s.take_due(ids::HEARTBEAT, Duration::from_millis(ms)) {
                sent += 1;
            }
        }
        assert_eq!(sent, 5);
        // HEARTBEAT can be neither turned off nor slowed below 1 Hz.
        assert!(matches!(
            s.set_interval(ids::HEARTBEAT, -1, Duration::from_secs(11)),
            Err(IntervalError::TooSlow { .. })
        ));
        assert!(
            s.set_interval(ids::HEARTBEAT, 5_000_000, Duration::from_secs(11))
                .is_err()
        );
        assert_eq!(s.interval(ids::HEARTBEAT), Some(Duration::from_millis(200)));
        // Others can; a faster rate than the control step is granted at the control rate.
        assert_eq!(
            s.set_interval(ids::SYS_STATUS, -1, Duration::ZERO),
            Ok(None)
        );
        assert!(!s.take_due(ids::SYS_STATUS, Duration::from_secs(20)));
        assert_eq!(
            s.set_interval(ids::ATTITUDE, 1_000, Duration::ZERO),
            Ok(Some(FASTEST_INTERVAL))
        );
        assert_eq!(
            s.set_interval(9999, 1000, Duration::ZERO),
            Err(IntervalError::Unknown(9999))
        );
    }

    #[test]
    fn a_faster_source_raises_the_limit_and_the_request_is_kept() {
        let mut s = Schedule::new(FASTEST_INTERVAL);
        let imu = Duration::from_millis(20);
        // 100 Hz asked before the IMU is heard: the control rate.
        assert_eq!(
            s.set_interval(ids::ATTITUDE, 10_000, Duration::ZERO),
            Ok(Some(FASTEST_INTERVAL))
        );
        s.set_fastest(ids::ATTITUDE, imu);
        assert_eq!(s.interval(ids::ATTITUDE), Some(imu));
        // The IMU goes quiet: back to the control rate, and the request returns with it.
        s.set_fastest(ids::ATTITUDE, FASTEST_INTERVAL);
        assert_eq!(s.interval(ids::ATTITUDE), Some(FASTEST_INTERVAL));
        s.set_fastest(ids::ATTITUDE, imu);
        assert_eq!(
            s.set_interval(ids::ATTITUDE, 25_000, Duration::ZERO),
            Ok(Some(Duration::from_millis(25)))
        );
        // Others keep the control-rate limit.
        assert_eq!(
            s.set_interval(ids::LOCAL_POSITION_NED, 20_000, Duration::ZERO),
            Ok(Some(FASTEST_INTERVAL))
        );
    }
}
