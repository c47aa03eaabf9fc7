//! A 1S LiPo: open-circuit voltage from the state of charge, sag through an internal resistance,
//! charge counted from the current drawn.

use serde::{Deserialize, Serialize};

/// Parameters of the gondola battery and of the current the gondola draws.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BatteryConfig {
    /// Capacity, mAh. Default 350.
    pub capacity_mah: f64,
    /// State of charge at start, fraction in [0, 1]. Default 1.0 (full, 4.2 V at rest).
    pub initial_charge: f64,
    /// Internal resistance, ohm. Default 0.15, *estimate* for a small 1S cell.
    pub internal_resistance_ohm: f64,
    /// Current of the electronics (microcontroller, radio, laser), A. Default 0.1, *estimate*.
    pub idle_current_a: f64,
    /// Current of one motor at its full thrust, A; a motor at thrust fraction `k` draws
    /// `k^1.5` of it (propeller power grows as thrust^1.5). Default 0.5, *estimate*.
    pub motor_full_current_a: f64,
}

impl Default for BatteryConfig {
    fn default() -> Self {
        Self {
            capacity_mah: 350.0,
            initial_charge: 1.0,
            internal_resistance_ohm: 0.15,
            idle_current_a: 0.1,
            motor_full_current_a: 0.5,
        }
    }
}

/// Open-circuit voltage of a LiPo cell against state of charge (typical discharge curve).
const OCV_TABLE: [(f64, f64); 12] = [
    (0.00, 3.27),
    (0.05, 3.61),
    (0.10, 3.69),
    (0.20, 3.73),
    (0.30, 3.77),
    (0.40, 3.79),
    (0.50, 3.82),
    (0.60, 3.87),
    (0.70, 3.92),
    (0.80, 3.98),
    (0.90, 4.06),
    (1.00, 4.20),
];

/// A 1S LiPo being discharged. The charge never goes below 0 (the model does not brown out).
#[derive(Clone, Debug)]
pub struct Battery {
    config: BatteryConfig,
    charge: f64,
    current_a: f64,
    consumed_mah: f64,
    consumed_j: f64,
}

impl Battery {
    /// A battery at `config.initial_charge`, drawing nothing yet.
    pub fn new(config: BatteryConfig) -> Self {
        let charge = if config.initial_charge.is_nan() {
            1.0
        } else {
            config.initial_charge.clamp(0.0, 1.0)
        };
        Self {
            config,
            charge,
            current_a: 0.0,
            consumed_mah: 0.0,
            consumed_j: 0.0,
        }
    }

    /// Draws `current_a` (negative values count as 0) for `dt_s` seconds.
    pub fn discharge(&mut self, current_a: f64, dt_s: f64) {
        let current_a = if current_a.is_finite() {
            current_a.max(0.0)
        } else {
            0.0
        };
        let dt_s = if dt_s.is_finite() { dt_s.max(0.0) } else { 0.0 };
        self.current_a = current_a;
        let voltage_v = self.voltage_v();
        let mah = current_a * dt_s / 3.6;
        self.consumed_mah += mah;
        self.consumed_j += voltage_v * current_a * dt_s;
        if self.config.capacity_mah > 0.0 {
            self.charge = (self.charge - mah / self.config.capacity_mah).max(0.0);
        } else {
            self.charge = 0.0;
        }
    }

    /// Current drawn by the electronics plus motors producing `motor_thrust_n`, each motor at a
    /// thrust fraction `|thrust| / limit` where `limits_n[i]` is its full thrust in that direction.
    pub fn load_current_a(&self, motor_thrust_n: [f64; 4], limits_n: [(f64, f64); 4]) -> f64 {
        let motors: f64 = motor_thrust_n
            .iter()
            .zip(limits_n)
            .map(|(&t, (positive, negative))| {
                let limit = if t >= 0.0 { positive } else { negative };
                if limit > 0.0 {
                    (t.abs() / limit).min(1.0).powf(1.5)
                } else {
                    0.0
                }
            })
            .sum();
        self.config.idle_current_a + self.config.motor_full_current_a * motors
    }

    /// Terminal voltage under the last current drawn, V.
    pub fn voltage_v(&self) -> f64 {
        open_circuit_voltage_v(self.charge) - self.current_a * self.config.internal_resistance_ohm
    }

    /// Last current drawn, A.
    pub fn current_a(&self) -> f64 {
        self.current_a
    }

    /// State of charge, fraction in [0, 1].
    pub fn charge(&self) -> f64 {
        self.charge
    }

    /// Charge drawn since start, mAh.
    pub fn consumed_mah(&self) -> f64 {
        self.consumed_mah
    }

    /// Energy drawn since start, J.
    pub fn consumed_j(&self) -> f64 {
        self.consumed_j
    }

    /// The battery's parameters.
    pub fn config(&self) -> &BatteryConfig {
        &self.config
    }
}

fn open_circuit_voltage_v(charge: f64) -> f64 {
    let mut prev = OCV_TABLE[0];
    for &(soc, v) in &OCV_TABLE[1..] {
        if charge <= soc {
            return prev.1 + (v - prev.1) * (charge - prev.0) / (soc - prev.0);
        }
        prev = (soc, v);
    }
    prev.1
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn open_circuit_voltage_rises_with_charge() {
        let mut last = 0.0;
        for k in 0..=100 {
            let v = open_circuit_voltage_v(k as f64 / 100.0);
            assert!(v > last, "{k}: {v}");
            last = v;
        }
        assert_eq!(open_circuit_voltage_v(1.0), 4.2);
        assert_eq!(open_circuit_voltage_v(0.0), 3.27);
    }

    #[test]
    fn drains_and_sags_under_load() {
        let mut b = Battery::new(BatteryConfig::default());
        assert_eq!(b.voltage_v(), 4.2);
        b.discharge(1.0, 0.001);
        let loaded = b.voltage_v();
        assert!((4.2 - loaded - 0.15).abs() < 1e-3, "{loaded}");
        // 0.35 A for one hour empties 350 mAh.
        for _ in 0..3600 {
            b.discharge(0.35, 1.0);
        }
        assert!(b.charge() < 1e-6, "{}", b.charge());
        assert!((b.consumed_mah() - 350.0).abs() < 0.1);
        b.discharge(0.0, 1.0);
        assert!((b.voltage_v() - 3.27).abs() < 1e-9);
    }

    #[test]
    fn motor_current_grows_with_thrust() {
        let b = Battery::new(BatteryConfig::default());
        let limits = [
            (0.059, 0.0354),
            (0.059, 0.0354),
            (0.045, 0.018),
            (0.045, 0.018),
        ];
        let idle = b.load_current_a([0.0; 4], limits);
        let half = b.load_current_a([0.0295, 0.0, 0.0, 0.0], limits);
        let full = b.load_current_a([0.059, -0.0354, 0.045, -0.018], limits);
        assert_eq!(idle, 0.1);
        assert!(idle < half && half < full);
        assert!((full - 2.1).abs() < 1e-9);
    }
}
