//! Pinhole projection of ego-frame points into a camera image, with nuScenes' `calibrated_sensor`
//! fields: `camera_intrinsic` (3×3), and the camera's pose in the ego frame as `translation` (m) and
//! `rotation` (unit quaternion w, x, y, z; camera → ego).

use serde::{Deserialize, Serialize};

#[derive(Debug, thiserror::Error)]
pub enum CameraError {
    #[error("cannot read calibration {path}: {message}")]
    Read { path: String, message: String },
    #[error("calibration {path}: {message}")]
    Invalid { path: String, message: String },
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraCalibration {
    pub camera_intrinsic: [[f64; 3]; 3],
    pub translation: [f64; 3],
    pub rotation: [f64; 4],
}

/// Points closer than this in front of the camera are not drawn.
const MIN_DEPTH_M: f64 = 0.5;

impl CameraCalibration {
    pub fn from_file(path: &std::path::Path) -> Result<Self, CameraError> {
        let name = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| CameraError::Read {
            path: name.clone(),
            message: e.to_string(),
        })?;
        let calib: Self = serde_json::from_str(&text).map_err(|e| CameraError::Invalid {
            path: name.clone(),
            message: format!(
                "{e} (expected camera_intrinsic [[3×3]], translation [x, y, z], rotation [w, x, y, z])"
            ),
        })?;
        calib.validate().map_err(|message| CameraError::Invalid {
            path: name,
            message,
        })?;
        Ok(calib)
    }

    pub fn validate(&self) -> Result<(), String> {
        let norm = self.rotation.iter().map(|q| q * q).sum::<f64>().sqrt();
        if !(norm.is_finite() && (norm - 1.0).abs() < 1e-3) {
            return Err(format!("rotation has norm {norm}, not a unit quaternion"));
        }
        let k = &self.camera_intrinsic;
        if !(k[0][0] > 0.0 && k[1][1] > 0.0) {
            return Err("camera_intrinsic needs positive focal lengths".into());
        }
        Ok(())
    }

    /// Camera → ego rotation matrix of the quaternion.
    fn rotation_matrix(&self) -> [[f64; 3]; 3] {
        let [w, x, y, z] = self.rotation;
        [
            [
                1.0 - 2.0 * (y * y + z * z),
                2.0 * (x * y - z * w),
                2.0 * (x * z + y * w),
            ],
            [
                2.0 * (x * y + z * w),
                1.0 - 2.0 * (x * x + z * z),
                2.0 * (y * z - x * w),
            ],
            [
                2.0 * (x * z - y * w),
                2.0 * (y * z + x * w),
                1.0 - 2.0 * (x * x + y * y),
            ],
        ]
    }

    /// Pixel (u, v) of an ego-frame point, or `None` when it is behind (or too near) the camera.
    pub fn project(&self, p: [f64; 3]) -> Option<(f64, f64)> {
        let r = self.rotation_matrix();
        let d = [
            p[0] - self.translation[0],
            p[1] - self.translation[1],
            p[2] - self.translation[2],
        ];
        // Ego → camera is the transpose of camera → ego.
        let c: Vec<f64> = (0..3)
            .map(|i| r[0][i] * d[0] + r[1][i] * d[1] + r[2][i] * d[2])
            .collect();
        if c[2] < MIN_DEPTH_M {
            return None;
        }
        let k = &self.camera_intrinsic;
        let u = (k[0][0] * c[0] + k[0][1] * c[1] + k[0][2] * c[2]) / c[2];
        let v = (k[1][0] * c[0] + k[1][1] * c[1] + k[1][2] * c[2]) / c[2];
        Some((u, v))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A front camera 1.5 m up looking along x: camera z = ego x, camera x = −ego y, camera y = −ego z.
    pub(crate) fn front_camera() -> CameraCalibration {
        // Quaternion of the rotation whose columns are the camera axes in ego coordinates:
        // x_c = (0, −1, 0), y_c = (0, 0, −1), z_c = (1, 0, 0).
        CameraCalibration {
            camera_intrinsic: [[1000.0, 0.0, 800.0], [0.0, 1000.0, 450.0], [0.0, 0.0, 1.0]],
            translation: [1.5, 0.0, 1.5],
            rotation: [0.5, -0.5, 0.5, -0.5],
        }
    }

    #[test]
    fn projects_ground_points() {
        let cam = front_camera();
        // 10 m ahead of the camera on the ground: centred horizontally, 1.5 m below the axis.
        let (u, v) = cam
            .project([11.5, 0.0, 0.0])
            .expect("in front of the camera");
        assert!(
            (u - 800.0).abs() < 1e-9 && (v - 600.0).abs() < 1e-9,
            "{u} {v}"
        );
        // A point to the left appears left of the centre.
        let (u, _) = cam
            .project([11.5, 2.0, 0.0])
            .expect("in front of the camera");
        assert!((u - 600.0).abs() < 1e-9, "{u}");
        assert_eq!(cam.project([0.0, 0.0, 0.0]), None);
    }
}
