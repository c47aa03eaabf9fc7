//! Geodetic origin: converts between the room's local NED frame and WGS-84 coordinates.

use serde::{Deserialize, Serialize};

/// Mean Earth radius (IUGG, metres). At room scale the flat-earth error is far below a millimetre.
const EARTH_RADIUS_M: f64 = 6_371_008.8;

/// The geodetic point that the room frame's origin (floor, centre of the flight area) maps to.
///
/// Conversions are flat-earth (equirectangular about the origin): exact enough for a room of a
/// few metres, and they round-trip to within floating-point error. Altitudes are metres above
/// mean sea level; local `z` points down, so `alt_amsl_m = origin.alt_amsl_m - z`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GeoOrigin {
    /// Latitude of the local origin, degrees (WGS-84).
    pub lat_deg: f64,
    /// Longitude of the local origin, degrees (WGS-84).
    pub lon_deg: f64,
    /// Altitude of the local origin (the floor), metres above mean sea level.
    pub alt_amsl_m: f64,
}

impl Default for GeoOrigin {
    /// A plausible indoor lab: Georgia Tech campus, Atlanta, floor at 290 m AMSL.
    fn default() -> Self {
        Self {
            lat_deg: 33.7771,
            lon_deg: -84.3980,
            alt_amsl_m: 290.0,
        }
    }
}

impl GeoOrigin {
    /// Local NED metres `[north, east, down]` of a geodetic point.
    pub fn to_ned(&self, lat_deg: f64, lon_deg: f64, alt_amsl_m: f64) -> [f64; 3] {
        let north_m = (lat_deg - self.lat_deg).to_radians() * EARTH_RADIUS_M;
        let mut dlon_deg = lon_deg - self.lon_deg;
        // Take the short way round the antimeridian.
        if dlon_deg > 180.0 {
            dlon_deg -= 360.0;
        } else if dlon_deg < -180.0 {
            dlon_deg += 360.0;
        }
        let east_m = dlon_deg.to_radians() * EARTH_RADIUS_M * self.lat_deg.to_radians().cos();
        [north_m, east_m, self.alt_amsl_m - alt_amsl_m]
    }

    /// Geodetic `(lat_deg, lon_deg, alt_amsl_m)` of a local NED point in metres.
    pub fn to_global(&self, ned_m: [f64; 3]) -> (f64, f64, f64) {
        let lat_deg = self.lat_deg + (ned_m[0] / EARTH_RADIUS_M).to_degrees();
        let cos_lat = self.lat_deg.to_radians().cos();
        let lon_deg = self.lon_deg + (ned_m[1] / (EARTH_RADIUS_M * cos_lat)).to_degrees();
        (lat_deg, lon_deg, self.alt_amsl_m - ned_m[2])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn origin_maps_to_zero() {
        let o = GeoOrigin::default();
        assert_eq!(
            o.to_ned(o.lat_deg, o.lon_deg, o.alt_amsl_m),
            [0.0, 0.0, 0.0]
        );
    }

    #[test]
    fn round_trip_room_scale() {
        let o = GeoOrigin::default();
        for ned in [[1.0, -1.0, -1.8], [-3.0, 2.5, 0.0], [10.0, 10.0, -5.0]] {
            let (lat, lon, alt) = o.to_global(ned);
            let back = o.to_ned(lat, lon, alt);
            for i in 0..3 {
                assert!((back[i] - ned[i]).abs() < 1e-9, "{ned:?} -> {back:?}");
            }
        }
    }

    #[test]
    fn one_metre_north_is_about_nine_microdegrees() {
        let o = GeoOrigin::default();
        let (lat, lon, alt) = o.to_global([1.0, 0.0, -1.8]);
        assert!((lat - o.lat_deg - 8.993e-6).abs() < 1e-8);
        assert_eq!(lon, o.lon_deg);
        assert!((alt - 291.8).abs() < 1e-12);
    }
}
