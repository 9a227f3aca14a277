//! IMU readings from the sensor's mounting point to the CoG in the vehicle frame.

use nalgebra::{Matrix3, Rotation3, Vector3};

/// Where the IMU sits: `rotation` takes sensor-frame vectors to the vehicle frame,
/// `lever` is its position relative to the CoG (m, vehicle frame).
#[derive(Debug, Clone)]
pub struct ImuMount {
    rotation: Matrix3<f64>,
    lever: Vector3<f64>,
    previous: Option<(f64, Vector3<f64>)>,
}

impl ImuMount {
    /// The previous gyro reading (time, rate) the angular acceleration is taken from: a
    /// session snapshot carries it.
    pub fn previous(&self) -> Option<(f64, Vector3<f64>)> {
        self.previous
    }

    /// Restores [`ImuMount::previous`].
    pub fn set_previous(&mut self, previous: Option<(f64, Vector3<f64>)>) {
        self.previous = previous;
    }

    /// From the drive format's mount: position (m) and roll, pitch, yaw (rad),
    /// `R = Rz(yaw) Ry(pitch) Rx(roll)`.
    pub fn new(position_m: [f64; 3], rpy_rad: [f64; 3]) -> ImuMount {
        let rotation =
            Rotation3::from_euler_angles(rpy_rad[0], rpy_rad[1], rpy_rad[2]).into_inner();
        ImuMount {
            rotation,
            lever: Vector3::from(position_m),
            previous: None,
        }
    }

    /// Specific force and rate at the CoG in the vehicle frame, from one sensor sample at `t`.
    ///
    /// A body point at `r` senses `f_cog + ω̇ × r + ω × (ω × r)`; the angular acceleration
    /// comes from consecutive samples (zero for the first).
    pub fn to_cog(
        &mut self,
        t: f64,
        accel: &Vector3<f64>,
        gyro: &Vector3<f64>,
    ) -> (Vector3<f64>, Vector3<f64>) {
        let w = self.rotation * gyro;
        let f = self.rotation * accel;
        let w_dot = match self.previous {
            Some((t0, w0)) if t > t0 => (w - w0) / (t - t0),
            _ => Vector3::zeros(),
        };
        self.previous = Some((t, w));
        let r = self.lever;
        (f - w_dot.cross(&r) - w.cross(&w.cross(&r)), w)
    }

    /// The rotation sensor -> vehicle frame.
    pub fn rotation(&self) -> &Matrix3<f64> {
        &self.rotation
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rotation_convention_is_zyx() {
        let m = ImuMount::new([0.0; 3], [0.0, 0.0, std::f64::consts::FRAC_PI_2]);
        // yaw +90 deg: the sensor's x axis points along the vehicle's y axis
        assert!((m.rotation() * Vector3::x() - Vector3::y()).norm() < 1e-12);
    }

    #[test]
    fn centripetal_term_of_the_lever_arm_is_removed() {
        let mut m = ImuMount::new([1.0, 0.0, 0.0], [0.0; 3]);
        let w = Vector3::new(0.0, 0.0, 0.5);
        // a point 1 m ahead of the CoG on a body turning at 0.5 rad/s senses -0.25 m/s^2 along x
        let sensed = Vector3::new(-0.25, 0.0, 9.81);
        let (f, _) = m.to_cog(0.0, &sensed, &w);
        assert!((f - Vector3::new(0.0, 0.0, 9.81)).norm() < 1e-12);
    }
}
