//! Pinhole cameras with Vulkan conventions: right-handed view space looking down −Z, clip-space
//! Y pointing down (row 0 of the image is the top) and depth from 0 (near) to 1 (far).

use glam::{Mat4, Vec3, Vec4};
use serde::{Deserialize, Serialize};

use crate::scene::Aabb;

/// A pinhole camera in scene-local coordinates, as a view plan stores it: eye, look-at target,
/// up hint, vertical FoV, aspect and clip planes (Vulkan conventions, see the module doc).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Camera {
    /// Scene-local coordinates (see `RenderScene::origin`).
    pub eye: Vec3,
    /// Point looked at, scene-local; it lands at the image centre.
    pub target: Vec3,
    /// Up hint (need not be unit or orthogonal to the view direction); when it is parallel to the
    /// view direction, [`Camera::view`] picks another axis.
    pub up: Vec3,
    /// Vertical field of view in radians.
    pub fov_y: f32,
    /// Width over height.
    pub aspect: f32,
    /// Distance to the near clip plane (depth 0), in scene units.
    pub near: f32,
    /// Distance to the far clip plane (depth 1), in scene units.
    pub far: f32,
}

impl Camera {
    /// A camera at `eye` looking at `target`, with near/far planes fitted to `bounds`.
    pub fn look_at(
        eye: Vec3,
        target: Vec3,
        up: Vec3,
        fov_y: f32,
        aspect: f32,
        bounds: &Aabb,
    ) -> Self {
        let (near, far) = clip_range(eye, bounds);
        Camera {
            eye,
            target,
            up,
            fov_y,
            aspect,
            near,
            far,
        }
    }

    /// World (scene-local) → view.
    pub fn view(&self) -> Mat4 {
        // An up vector parallel to the view direction has no defined roll: pick another axis.
        let dir = (self.target - self.eye).normalize_or_zero();
        let up = if dir.cross(self.up).length_squared() < 1e-8 {
            dir.any_orthonormal_vector()
        } else {
            self.up
        };
        Mat4::look_at_rh(self.eye, self.target, up)
    }

    /// View → clip, Y flipped so that +Y in view space is up in the image.
    pub fn proj(&self) -> Mat4 {
        let mut p = Mat4::perspective_rh(self.fov_y, self.aspect, self.near, self.far);
        p.y_axis.y = -p.y_axis.y;
        p
    }

    /// World (scene-local) → clip: [`Camera::proj`] · [`Camera::view`].
    pub fn view_proj(&self) -> Mat4 {
        self.proj() * self.view()
    }

    /// Focal lengths and principal point in pixels for an image of `width` × `height`.
    pub fn intrinsics(&self, width: u32, height: u32) -> [f32; 4] {
        let fy = height as f32 * 0.5 / (self.fov_y * 0.5).tan();
        let fx = fy * width as f32 / height as f32 / self.aspect;
        [fx, fy, width as f32 * 0.5, height as f32 * 0.5]
    }

    /// The six frustum planes (a·x + b·y + c·z + d ≥ 0 inside), from the clip matrix.
    pub fn frustum(&self) -> [Vec4; 6] {
        let m = self.view_proj();
        let r = [m.row(0), m.row(1), m.row(2), m.row(3)];
        [
            r[3] + r[0],
            r[3] - r[0],
            r[3] + r[1],
            r[3] - r[1],
            r[2],
            r[3] - r[2],
        ]
    }

    /// Whether `b` may be visible: false only when it lies wholly outside one frustum plane.
    pub fn sees(&self, b: &Aabb) -> bool {
        if b.is_empty() {
            return false;
        }
        self.frustum().iter().all(|p| {
            let n = p.truncate();
            // The box corner furthest along the plane normal.
            let c = Vec3::select(n.cmpge(Vec3::ZERO), b.max, b.min);
            n.dot(c) + p.w >= 0.0
        })
    }
}

/// Near and far distances that hold the whole box from `eye`: far just past the furthest
/// corner, near at the box's nearest point (or a small fraction of far when the eye is inside),
/// never below far / 10⁴ so that depth keeps its precision.
pub fn clip_range(eye: Vec3, b: &Aabb) -> (f32, f32) {
    let corners = (0..8).map(|i| {
        Vec3::new(
            if i & 1 == 0 { b.min.x } else { b.max.x },
            if i & 2 == 0 { b.min.y } else { b.max.y },
            if i & 4 == 0 { b.min.z } else { b.max.z },
        )
    });
    let far = corners.map(|c| c.distance(eye)).fold(0.0f32, f32::max) * 1.01 + 1e-3;
    let nearest = eye.clamp(b.min, b.max).distance(eye) * 0.9;
    (nearest.max(far * 1e-4), far)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn unit_box() -> Aabb {
        Aabb {
            min: Vec3::splat(-1.0),
            max: Vec3::splat(1.0),
        }
    }

    fn project(cam: &Camera, p: Vec3) -> Vec3 {
        let c = cam.view_proj() * p.extend(1.0);
        c.truncate() / c.w
    }

    #[test]
    fn look_at_puts_target_at_centre_and_up_at_top() {
        let cam = Camera::look_at(
            Vec3::new(0.0, 0.0, 10.0),
            Vec3::ZERO,
            Vec3::Y,
            60f32.to_radians(),
            1.5,
            &unit_box(),
        );
        let c = project(&cam, Vec3::ZERO);
        assert!(c.x.abs() < 1e-6 && c.y.abs() < 1e-6);
        assert!(c.z > 0.0 && c.z < 1.0);
        // +Y in the world is up in the image: negative NDC y (row 0 is the top).
        assert!(project(&cam, Vec3::new(0.0, 1.0, 0.0)).y < 0.0);
        // +X is to the right.
        assert!(project(&cam, Vec3::new(1.0, 0.0, 0.0)).x > 0.0);
    }

    #[test]
    fn fov_edges_land_on_ndc_edges() {
        let fov = 40f32.to_radians();
        let aspect = 2.0;
        let cam = Camera::look_at(
            Vec3::new(0.0, 0.0, 5.0),
            Vec3::ZERO,
            Vec3::Y,
            fov,
            aspect,
            &unit_box(),
        );
        let d = 5.0;
        let h = d * (fov * 0.5).tan();
        let top = project(&cam, Vec3::new(0.0, h, 0.0));
        let right = project(&cam, Vec3::new(h * aspect, 0.0, 0.0));
        assert!((top.y + 1.0).abs() < 1e-5, "{top}");
        assert!((right.x - 1.0).abs() < 1e-5, "{right}");
        let [fx, fy, cx, cy] = cam.intrinsics(200, 100);
        assert!((fx - fy).abs() < 1e-3 && cx == 100.0 && cy == 50.0);
        assert!((fy - 50.0 / (fov * 0.5).tan()).abs() < 1e-3);
    }

    #[test]
    fn projection_round_trips_and_depth_spans_zero_to_one() {
        let cam = Camera {
            eye: Vec3::new(3.0, 4.0, 5.0),
            target: Vec3::new(-1.0, 0.5, 0.0),
            up: Vec3::Z,
            fov_y: 1.0,
            aspect: 1.3,
            near: 0.5,
            far: 50.0,
        };
        let vp = cam.view_proj();
        let inv = vp.inverse();
        for p in [
            Vec3::new(-1.0, 0.5, 0.0),
            Vec3::new(0.3, -0.2, 0.7),
            Vec3::new(-2.0, 1.0, -1.0),
        ] {
            let c = vp * p.extend(1.0);
            let back = inv * c;
            assert!((back.truncate() / back.w - p).length() < 1e-4);
        }
        let fwd = (cam.target - cam.eye).normalize();
        let z = |dist: f32| project(&cam, cam.eye + fwd * dist).z;
        assert!(z(0.5).abs() < 1e-6);
        assert!((z(50.0) - 1.0).abs() < 1e-5);
    }

    #[test]
    fn frustum_keeps_visible_and_drops_hidden_boxes() {
        let cam = Camera::look_at(
            Vec3::new(0.0, 0.0, 10.0),
            Vec3::ZERO,
            Vec3::Y,
            0.5,
            1.0,
            &unit_box(),
        );
        assert!(cam.sees(&unit_box()));
        let behind = Aabb {
            min: Vec3::new(-1.0, -1.0, 11.0),
            max: Vec3::new(1.0, 1.0, 12.0),
        };
        let aside = Aabb {
            min: Vec3::new(50.0, 0.0, 0.0),
            max: Vec3::new(51.0, 1.0, 1.0),
        };
        assert!(!cam.sees(&behind));
        assert!(!cam.sees(&aside));
        let (near, far) = clip_range(Vec3::new(0.0, 0.0, 10.0), &unit_box());
        assert!(
            near > 8.0 && near < 9.0 && far > 11.09 && far < 11.3,
            "{near} {far}"
        );
    }
}
