//! WGS84 geodesy: geodetic <-> ECEF <-> local ENU.
//!
//! Only the edges of driftless speak WGS84 (importers, server I/O); inside,
//! positions are metres in a local east-north-up frame about an origin.

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

/// WGS84 semi-major axis (m).
pub const WGS84_A: f64 = 6_378_137.0;
/// WGS84 flattening.
pub const WGS84_F: f64 = 1.0 / 298.257_223_563;
/// WGS84 first eccentricity squared, `f (2 - f)`.
pub const WGS84_E2: f64 = WGS84_F * (2.0 - WGS84_F);

/// A WGS84 geodetic position; the field names are those of `drive.json`'s
/// `origin`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Geodetic {
    /// Latitude, degrees north.
    pub lat_deg: f64,
    /// Longitude, degrees east.
    pub lon_deg: f64,
    /// Height above the WGS84 ellipsoid, m.
    pub alt_m: f64,
}

impl Geodetic {
    /// Earth-centred, earth-fixed coordinates (m).
    pub fn to_ecef(&self) -> Vector3<f64> {
        let (lat, lon) = (self.lat_deg.to_radians(), self.lon_deg.to_radians());
        let (sl, cl) = lat.sin_cos();
        let (so, co) = lon.sin_cos();
        // Prime vertical radius of curvature.
        let n = WGS84_A / (1.0 - WGS84_E2 * sl * sl).sqrt();
        Vector3::new(
            (n + self.alt_m) * cl * co,
            (n + self.alt_m) * cl * so,
            (n * (1.0 - WGS84_E2) + self.alt_m) * sl,
        )
    }

    /// Geodetic coordinates of an ECEF point.
    pub fn from_ecef(p: &Vector3<f64>) -> Geodetic {
        let lon = p.y.atan2(p.x);
        let r = p.x.hypot(p.y);
        // Iterate on the latitude (converges in a few steps near the surface);
        // the height formula below is stable at every latitude.
        let mut lat = p.z.atan2(r * (1.0 - WGS84_E2));
        for _ in 0..10 {
            let sl = lat.sin();
            let n = WGS84_A / (1.0 - WGS84_E2 * sl * sl).sqrt();
            let next = (p.z + WGS84_E2 * n * sl).atan2(r);
            let done = (next - lat).abs() < 1e-15;
            lat = next;
            if done {
                break;
            }
        }
        let (sl, cl) = lat.sin_cos();
        let alt = r * cl + p.z * sl - WGS84_A * (1.0 - WGS84_E2 * sl * sl).sqrt();
        Geodetic {
            lat_deg: lat.to_degrees(),
            lon_deg: lon.to_degrees(),
            alt_m: alt,
        }
    }
}

/// A local east-north-up frame tangent to the ellipsoid at `origin`.
#[derive(Debug, Clone)]
pub struct EnuFrame {
    origin: Geodetic,
    origin_ecef: Vector3<f64>,
    /// Rows are the east, north and up unit vectors in ECEF.
    ecef_to_enu: Matrix3<f64>,
}

impl EnuFrame {
    /// The ENU frame about `origin`.
    pub fn new(origin: Geodetic) -> EnuFrame {
        let (lat, lon) = (origin.lat_deg.to_radians(), origin.lon_deg.to_radians());
        let (sl, cl) = lat.sin_cos();
        let (so, co) = lon.sin_cos();
        #[rustfmt::skip]
        let ecef_to_enu = Matrix3::new(
            -so,       co,      0.0,
            -sl * co, -sl * so, cl,
             cl * co,  cl * so, sl,
        );
        EnuFrame {
            origin,
            origin_ecef: origin.to_ecef(),
            ecef_to_enu,
        }
    }

    /// The frame's geodetic origin.
    pub fn origin(&self) -> Geodetic {
        self.origin
    }

    /// ENU coordinates (m) of a geodetic position.
    pub fn to_enu(&self, g: &Geodetic) -> Vector3<f64> {
        self.ecef_to_enu * (g.to_ecef() - self.origin_ecef)
    }

    /// The rotation from ECEF axes to this frame's east, north, up.
    pub fn ecef_to_enu(&self) -> Matrix3<f64> {
        self.ecef_to_enu
    }

    /// ENU coordinates (m) of an ECEF position (m).
    pub fn ecef_to_enu_point(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.ecef_to_enu * (p - self.origin_ecef)
    }

    /// Geodetic position of an ENU point.
    pub fn to_geodetic(&self, enu: &Vector3<f64>) -> Geodetic {
        Geodetic::from_ecef(&(self.origin_ecef + self.ecef_to_enu.transpose() * enu))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ecef_of_known_points() {
        let p = Geodetic {
            lat_deg: 0.0,
            lon_deg: 0.0,
            alt_m: 0.0,
        }
        .to_ecef();
        assert!((p - Vector3::new(WGS84_A, 0.0, 0.0)).norm() < 1e-9);
        let b = WGS84_A * (1.0 - WGS84_F);
        let p = Geodetic {
            lat_deg: 90.0,
            lon_deg: 0.0,
            alt_m: 10.0,
        }
        .to_ecef();
        assert!((p.z - (b + 10.0)).abs() < 1e-6 && p.x.abs() < 1e-6);
    }

    #[test]
    fn ecef_round_trip() {
        for &(lat, lon, alt) in &[
            (48.78, 11.47, 419.0),
            (-33.9, 151.2, -20.0),
            (89.9, -170.0, 5000.0),
        ] {
            let g = Geodetic {
                lat_deg: lat,
                lon_deg: lon,
                alt_m: alt,
            };
            let back = Geodetic::from_ecef(&g.to_ecef());
            assert!((back.lat_deg - lat).abs() < 1e-10, "{back:?}");
            assert!((back.lon_deg - lon).abs() < 1e-10, "{back:?}");
            assert!((back.alt_m - alt).abs() < 1e-6, "{back:?}");
        }
    }

    #[test]
    fn enu_axes_point_east_north_up() {
        let o = Geodetic {
            lat_deg: 48.78,
            lon_deg: 11.47,
            alt_m: 400.0,
        };
        let f = EnuFrame::new(o);
        let north = f.to_enu(&Geodetic {
            lat_deg: 48.781,
            ..o
        });
        // 0.001 deg of latitude is about 111.2 m here.
        assert!(
            (north.y - 111.2).abs() < 0.2 && north.x.abs() < 1e-6,
            "{north:?}"
        );
        let east = f.to_enu(&Geodetic {
            lon_deg: 11.471,
            ..o
        });
        // 0.001 deg of longitude is about 73.5 m at 48.78 N.
        assert!(
            (east.x - 73.5).abs() < 0.2 && east.y.abs() < 0.01,
            "{east:?}"
        );
        let up = f.to_enu(&Geodetic { alt_m: 410.0, ..o });
        assert!((up - Vector3::new(0.0, 0.0, 10.0)).norm() < 1e-6);
        let p = Vector3::new(-120.0, 35.0, 2.5);
        assert!((f.to_enu(&f.to_geodetic(&p)) - p).norm() < 1e-6);
    }
}
