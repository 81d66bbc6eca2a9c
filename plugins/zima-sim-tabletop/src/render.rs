//! A small hand-written software rasteriser (no GPU, no external renderer).
//!
//! - **Geometry**: the scene is a list of flat-coloured triangles built per frame: the table as a
//!   slab with its top at `z = 0`, objects as boxes and 16-sided cylinders, the container and the
//!   drawer cabinet as boxes, the robot as boxes between consecutive FK link frames (plus blocks
//!   at the joints, the hand and the two fingers at their URDF frames).
//! - **Cameras**: pinhole, OpenCV axes (x right, y down, z forward), square pixels, vertical field
//!   of view given in degrees. Two exterior cameras at fixed poses looking at the workspace and a
//!   wrist camera rigidly mounted on `panda_hand` looking along the approach axis.
//! - **Rasterisation**: triangles are clipped against the near plane (`z = 0.01` m), projected,
//!   and filled by edge functions over their bounding box, sampling pixel centres; a z-buffer on
//!   `1/z` (interpolated linearly in screen space, hence perspective-correct) resolves visibility.
//! - **Shading**: flat Lambert per triangle with one directional light:
//!   `rgb · (ambient + intensity · max(0, n·l))`, the normal flipped toward the camera (two-sided),
//!   clamped and quantised to 8 bits. Uncovered pixels get the background colour.
//!
//! All arithmetic is in `f32` in a fixed order, so a frame is bit-identical for identical inputs.

use crate::world::{Colour, Object, Shape, World};
use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};
use zima_core::observation::Image;
use zima_embodiments::kinematics::SplitMix;

/// Near clipping plane (m).
pub const NEAR: f32 = 0.01;
/// Segments of a cylinder.
pub const CYLINDER_SEGMENTS: usize = 16;

/// One flat-coloured triangle in world coordinates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tri {
    /// Vertices.
    pub v: [Vector3<f32>; 3],
    /// Base colour (linear RGB in [0, 1]).
    pub rgb: [f32; 3],
}

/// A triangle soup.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Mesh {
    /// The triangles.
    pub tris: Vec<Tri>,
}

fn f32v(v: Vector3<f64>) -> Vector3<f32> {
    Vector3::new(v.x as f32, v.y as f32, v.z as f32)
}

impl Mesh {
    fn quad(&mut self, a: Vector3<f32>, b: Vector3<f32>, c: Vector3<f32>, d: Vector3<f32>, rgb: [f32; 3]) {
        self.tris.push(Tri { v: [a, b, c], rgb });
        self.tris.push(Tri { v: [a, c, d], rgb });
    }

    /// An oriented box: `pose` places its centre, `half` its half extents along local x, y, z.
    pub fn add_box(&mut self, pose: &Isometry3<f64>, half: [f64; 3], rgb: [f32; 3]) {
        let mut c = [Vector3::zeros(); 8];
        for (k, ck) in c.iter_mut().enumerate() {
            let s = |bit: usize, h: f64| if k & bit != 0 { h } else { -h };
            let local = nalgebra::Point3::new(s(1, half[0]), s(2, half[1]), s(4, half[2]));
            *ck = f32v((pose * local).coords);
        }
        // Faces: -x, +x, -y, +y, -z, +z.
        for f in [[0, 2, 6, 4], [1, 5, 7, 3], [0, 4, 5, 1], [2, 3, 7, 6], [0, 1, 3, 2], [4, 6, 7, 5]] {
            self.quad(c[f[0]], c[f[1]], c[f[2]], c[f[3]], rgb);
        }
    }

    /// An axis-aligned box between two corners.
    pub fn add_aabb(&mut self, min: [f64; 3], max: [f64; 3], rgb: [f32; 3]) {
        let centre = Vector3::new((min[0] + max[0]) / 2.0, (min[1] + max[1]) / 2.0, (min[2] + max[2]) / 2.0);
        let half = [(max[0] - min[0]) / 2.0, (max[1] - min[1]) / 2.0, (max[2] - min[2]) / 2.0];
        self.add_box(&Isometry3::from_parts(Translation3::from(centre), UnitQuaternion::identity()), half, rgb);
    }

    /// An upright cylinder with its centre at `centre`.
    pub fn add_cylinder(&mut self, centre: Vector3<f64>, radius: f64, height: f64, rgb: [f32; 3]) {
        let n = CYLINDER_SEGMENTS;
        let (zb, zt) = ((centre.z - height / 2.0) as f32, (centre.z + height / 2.0) as f32);
        let (cx, cy) = (centre.x as f32, centre.y as f32);
        let r = radius as f32;
        let pt = |k: usize, z: f32| {
            let a = (k % n) as f32 * std::f32::consts::TAU / n as f32;
            Vector3::new(cx + r * a.cos(), cy + r * a.sin(), z)
        };
        let top = Vector3::new(cx, cy, zt);
        let bot = Vector3::new(cx, cy, zb);
        for k in 0..n {
            self.quad(pt(k, zb), pt(k + 1, zb), pt(k + 1, zt), pt(k, zt), rgb);
            self.tris.push(Tri { v: [top, pt(k, zt), pt(k + 1, zt)], rgb });
            self.tris.push(Tri { v: [bot, pt(k + 1, zb), pt(k, zb)], rgb });
        }
    }

    /// A box whose long axis runs from `a` to `b` with square cross-section `width`.
    pub fn add_segment(&mut self, a: Vector3<f64>, b: Vector3<f64>, width: f64, rgb: [f32; 3]) {
        let d = b - a;
        let len = d.norm();
        if len < 1e-6 {
            return;
        }
        let x = d / len;
        let helper = if x.z.abs() < 0.9 { Vector3::z() } else { Vector3::x() };
        let y = x.cross(&helper).normalize();
        let z = x.cross(&y);
        let rot =
            UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, y, z])));
        let pose = Isometry3::from_parts(Translation3::from((a + b) / 2.0), rot);
        self.add_box(&pose, [len / 2.0, width / 2.0, width / 2.0], rgb);
    }

    /// A movable object.
    pub fn add_object(&mut self, o: &Object) {
        let rgb = o.colour.rgb();
        match o.shape {
            Shape::Cube { size } => self.add_box(&o.pose(), [size / 2.0; 3], rgb),
            Shape::Cylinder { radius, height } => self.add_cylinder(o.pos, radius, height, rgb),
        }
    }
}

/// A pinhole camera; `pose` maps camera coordinates (x right, y down, z forward) to the world.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Camera {
    /// Camera-to-world pose.
    pub pose: Isometry3<f64>,
    /// Vertical field of view (degrees).
    pub fov_y_deg: f64,
}

impl Camera {
    /// A camera at `eye` looking at `target` with world +z up in the image.
    pub fn look_at(eye: Vector3<f64>, target: Vector3<f64>, fov_y_deg: f64) -> Camera {
        let f = (target - eye).try_normalize(1e-12).unwrap_or_else(Vector3::x);
        let x = f.cross(&Vector3::z()).try_normalize(1e-12).unwrap_or_else(Vector3::y);
        let y = f.cross(&x);
        let rot =
            UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, y, f])));
        Camera { pose: Isometry3::from_parts(Translation3::from(eye), rot), fov_y_deg }
    }

    /// The wrist camera for a given `panda_hand` pose: 8 cm off the hand along its x axis, just
    /// past the hand body (7 cm along the approach axis), looking along the approach axis tilted
    /// 30° toward the fingers (which show at the bottom of the image).
    pub fn wrist(hand: &Isometry3<f64>) -> Camera {
        let z = Vector3::new(-0.577, 0.0, 1.0).normalize();
        let x = Vector3::y();
        let y = z.cross(&x);
        let rot =
            UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, y, z])));
        let mount = Isometry3::from_parts(Translation3::new(0.08, 0.0, 0.07), rot);
        Camera { pose: hand * mount, fov_y_deg: 80.0 }
    }
}

/// A directional light.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Light {
    /// Unit direction *toward* the light (world).
    pub dir: [f32; 3],
    /// Diffuse intensity.
    pub intensity: f32,
    /// Ambient term.
    pub ambient: f32,
}

/// Which visual perturbations a scene gets. They change pixels only: the physics and the task
/// never read them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
pub struct Perturbations {
    /// Random light direction and intensity.
    pub lighting: bool,
    /// Random table and background colours.
    pub background: bool,
    /// Number of render-only distractor objects (they exist only in the images).
    pub distractors: usize,
    /// Jitter of the exterior camera poses (±3 cm eye, ±3 cm look-at point).
    pub camera_jitter: bool,
}

impl Perturbations {
    /// Everything on, with `distractors` distractors.
    pub fn all(distractors: usize) -> Perturbations {
        Perturbations { lighting: true, background: true, distractors, camera_jitter: true }
    }
}

/// The resolved look of one episode (from [`Perturbations`] and a seed).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Visuals {
    /// Background (wall) colour.
    pub background: [f32; 3],
    /// Table colour.
    pub table: [f32; 3],
    /// The light.
    pub light: Light,
    /// The two exterior cameras.
    pub exterior: [Camera; 2],
    /// Render-only distractor objects.
    pub distractors: Vec<Object>,
}

/// Where the exterior cameras look.
const LOOK_AT: [f64; 3] = [0.42, 0.0, 0.16];
const EXT1_EYE: [f64; 3] = [0.50, 0.90, 0.68];
const EXT2_EYE: [f64; 3] = [1.18, -0.62, 0.62];
const EXT_FOV: f64 = 60.0;

impl Visuals {
    /// The unperturbed look.
    pub fn nominal() -> Visuals {
        let target = Vector3::from(LOOK_AT);
        Visuals {
            background: [0.78, 0.80, 0.84],
            table: [0.55, 0.42, 0.30],
            light: Light { dir: normalize3([0.3, 0.2, 1.0]), intensity: 0.75, ambient: 0.35 },
            exterior: [
                Camera::look_at(Vector3::from(EXT1_EYE), target, EXT_FOV),
                Camera::look_at(Vector3::from(EXT2_EYE), target, EXT_FOV),
            ],
            distractors: Vec::new(),
        }
    }

    /// Samples a perturbed look. `rng` must be a stream that the physics never uses; `world` is
    /// only read, to keep distractors off the real objects.
    pub fn sample(p: &Perturbations, rng: &mut SplitMix, world: &World) -> Visuals {
        let mut v = Visuals::nominal();
        // Every draw happens whether or not its flag is set, so flags don't shift each other.
        let az = rng.range(-std::f64::consts::PI, std::f64::consts::PI);
        let el = rng.range(0.5, 1.4);
        let inten = rng.range(0.45, 1.05) as f32;
        let amb = rng.range(0.2, 0.5) as f32;
        if p.lighting {
            v.light = Light {
                dir: normalize3([(el.cos() * az.cos()) as f32, (el.cos() * az.sin()) as f32, el.sin() as f32]),
                intensity: inten,
                ambient: amb,
            };
        }
        let table = [rng.range(0.2, 0.8) as f32, rng.range(0.2, 0.8) as f32, rng.range(0.2, 0.8) as f32];
        let bg = [rng.range(0.1, 0.95) as f32, rng.range(0.1, 0.95) as f32, rng.range(0.1, 0.95) as f32];
        if p.background {
            v.table = table;
            v.background = bg;
        }
        let mut jit = [0.0; 12];
        for j in &mut jit {
            *j = rng.range(-0.03, 0.03);
        }
        if p.camera_jitter {
            let target = Vector3::from(LOOK_AT);
            v.exterior = [
                Camera::look_at(
                    Vector3::from(EXT1_EYE) + Vector3::new(jit[0], jit[1], jit[2]),
                    target + Vector3::new(jit[3], jit[4], jit[5]),
                    EXT_FOV,
                ),
                Camera::look_at(
                    Vector3::from(EXT2_EYE) + Vector3::new(jit[6], jit[7], jit[8]),
                    target + Vector3::new(jit[9], jit[10], jit[11]),
                    EXT_FOV,
                ),
            ];
        }
        let mut taken: Vec<(f64, f64, f64)> =
            world.objects.iter().map(|o| (o.pos.x, o.pos.y, o.shape.footprint_radius())).collect();
        taken.extend(world.targets.iter().map(|t| (t.xy.x, t.xy.y, t.radius)));
        if let Some(c) = &world.container {
            taken.push((c.xy.x, c.xy.y, c.outer_half() * 1.5));
        }
        if let Some(d) = &world.drawer {
            taken.push((d.xy.x - 0.1, d.xy.y, 0.25));
        }
        for _ in 0..p.distractors {
            let colour = Colour::ALL[(rng.next_u64() % Colour::ALL.len() as u64) as usize];
            let cube = rng.unit() < 0.5;
            let shape = if cube {
                Shape::Cube { size: rng.range(0.03, 0.05) }
            } else {
                Shape::Cylinder { radius: rng.range(0.015, 0.025), height: rng.range(0.03, 0.07) }
            };
            let yaw = rng.range(-1.0, 1.0);
            let r = shape.footprint_radius();
            for _ in 0..50 {
                let (x, y) = (rng.range(0.3, 0.75), rng.range(-0.35, 0.35));
                if taken.iter().all(|&(tx, ty, tr)| ((tx - x).powi(2) + (ty - y).powi(2)).sqrt() > tr + r + 0.03) {
                    taken.push((x, y, r));
                    v.distractors.push(Object {
                        shape,
                        colour,
                        pos: Vector3::new(x, y, shape.height() / 2.0),
                        yaw,
                        support: None,
                    });
                    break;
                }
            }
        }
        v
    }
}

fn normalize3(v: [f32; 3]) -> [f32; 3] {
    let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt().max(1e-12);
    [v[0] / n, v[1] / n, v[2] / n]
}

/// Reusable buffers and the rasteriser.
#[derive(Debug, Clone, Default)]
pub struct Renderer {
    depth: Vec<f32>,
}

#[derive(Clone, Copy)]
struct CamVert {
    p: Vector3<f32>,
}

impl Renderer {
    /// A renderer with empty buffers.
    pub fn new() -> Renderer {
        Renderer::default()
    }

    /// Renders `mesh` from `cam` into a `width × height` RGB8 image.
    pub fn render(
        &mut self,
        mesh: &Mesh,
        cam: &Camera,
        light: &Light,
        background: [f32; 3],
        width: usize,
        height: usize,
    ) -> Image {
        let bg = [q8(background[0]), q8(background[1]), q8(background[2])];
        let mut img = Image::filled(width.max(1), height.max(1), bg);
        let (width, height) = (img.width, img.height);
        self.depth.clear();
        self.depth.resize(width * height, 0.0);
        let inv = cam.pose.inverse();
        let rot: Matrix3<f32> = inv.rotation.to_rotation_matrix().matrix().map(|x| x as f32);
        let tr: Vector3<f32> = f32v(inv.translation.vector);
        let eye = f32v(cam.pose.translation.vector);
        let focal = (height as f32 / 2.0) / ((cam.fov_y_deg as f32).to_radians() / 2.0).tan().max(1e-6);
        let (cx, cy) = (width as f32 / 2.0, height as f32 / 2.0);
        let l = Vector3::new(light.dir[0], light.dir[1], light.dir[2]);
        for t in &mesh.tris {
            let mut n = (t.v[1] - t.v[0]).cross(&(t.v[2] - t.v[0]));
            let nn = n.norm();
            if nn < 1e-12 {
                continue;
            }
            n /= nn;
            if n.dot(&(eye - t.v[0])) < 0.0 {
                n = -n;
            }
            let shade = light.ambient + light.intensity * n.dot(&l).max(0.0);
            let rgb = [q8(t.rgb[0] * shade), q8(t.rgb[1] * shade), q8(t.rgb[2] * shade)];
            let cv =
                [CamVert { p: rot * t.v[0] + tr }, CamVert { p: rot * t.v[1] + tr }, CamVert { p: rot * t.v[2] + tr }];
            // Near-plane clipping (Sutherland–Hodgman against z ≥ NEAR).
            let mut poly: [Vector3<f32>; 4] = [Vector3::zeros(); 4];
            let mut np = 0;
            for i in 0..3 {
                let a = cv[i].p;
                let b = cv[(i + 1) % 3].p;
                let (ina, inb) = (a.z >= NEAR, b.z >= NEAR);
                if ina {
                    poly[np] = a;
                    np += 1;
                }
                if ina != inb && np < 4 {
                    let s = (NEAR - a.z) / (b.z - a.z);
                    poly[np] = a + (b - a) * s;
                    np += 1;
                }
            }
            if np < 3 {
                continue;
            }
            let proj = |p: &Vector3<f32>| [focal * p.x / p.z + cx, focal * p.y / p.z + cy, 1.0 / p.z];
            let s: Vec<[f32; 3]> = poly[..np].iter().map(proj).collect();
            for k in 1..np - 1 {
                self.fill(&mut img, [s[0], s[k], s[k + 1]], rgb);
            }
        }
        img
    }

    fn fill(&mut self, img: &mut Image, v: [[f32; 3]; 3], rgb: [u8; 3]) {
        let (w, h) = (img.width, img.height);
        let area = (v[1][0] - v[0][0]) * (v[2][1] - v[0][1]) - (v[2][0] - v[0][0]) * (v[1][1] - v[0][1]);
        if !area.is_finite() || area.abs() < 1e-9 {
            return;
        }
        let minx = v[0][0].min(v[1][0]).min(v[2][0]).floor().max(0.0);
        let maxx = v[0][0].max(v[1][0]).max(v[2][0]).ceil().min(w as f32);
        let miny = v[0][1].min(v[1][1]).min(v[2][1]).floor().max(0.0);
        let maxy = v[0][1].max(v[1][1]).max(v[2][1]).ceil().min(h as f32);
        if minx >= maxx || miny >= maxy {
            return;
        }
        let inv_area = 1.0 / area;
        let edge =
            |a: [f32; 3], b: [f32; 3], px: f32, py: f32| (b[0] - a[0]) * (py - a[1]) - (b[1] - a[1]) * (px - a[0]);
        for py in miny as usize..maxy as usize {
            let fy = py as f32 + 0.5;
            for px in minx as usize..maxx as usize {
                let fx = px as f32 + 0.5;
                let w0 = edge(v[1], v[2], fx, fy) * inv_area;
                let w1 = edge(v[2], v[0], fx, fy) * inv_area;
                let w2 = edge(v[0], v[1], fx, fy) * inv_area;
                if w0 < 0.0 || w1 < 0.0 || w2 < 0.0 {
                    continue;
                }
                let iz = w0 * v[0][2] + w1 * v[1][2] + w2 * v[2][2];
                let k = py * w + px;
                if iz > self.depth[k] {
                    self.depth[k] = iz;
                    img.data[3 * k..3 * k + 3].copy_from_slice(&rgb);
                }
            }
        }
    }
}

fn q8(x: f32) -> u8 {
    (x.clamp(0.0, 1.0) * 255.0).round() as u8
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn box_in_front_of_camera_is_drawn_with_depth_order() {
        let mut m = Mesh::default();
        m.add_aabb([0.9, -0.1, -0.1], [1.1, 0.1, 0.1], [1.0, 0.0, 0.0]);
        m.add_aabb([0.5, -0.02, -0.02], [0.55, 0.02, 0.02], [0.0, 1.0, 0.0]);
        let cam = Camera::look_at(Vector3::zeros(), Vector3::x(), 60.0);
        let light = Light { dir: [-1.0, 0.0, 0.0], intensity: 1.0, ambient: 0.0 };
        let img = Renderer::new().render(&m, &cam, &light, [0.0, 0.0, 1.0], 32, 32);
        let px = |x: usize, y: usize| &img.data[(y * 32 + x) * 3..(y * 32 + x) * 3 + 3];
        assert_eq!(px(16, 16), [0, 255, 0], "near green box in front");
        assert_eq!(px(13, 16), [255, 0, 0], "far red box behind");
        assert_eq!(px(0, 0), [0, 0, 255], "background");
    }

    #[test]
    fn triangles_behind_the_camera_are_clipped() {
        let mut m = Mesh::default();
        // A big quad crossing the camera plane.
        m.add_aabb([-1.0, -1.0, -0.3], [3.0, 1.0, -0.2], [1.0, 1.0, 1.0]);
        let cam = Camera::look_at(Vector3::zeros(), Vector3::new(1.0, 0.0, -0.3), 60.0);
        let light = Light { dir: [0.0, 0.0, 1.0], intensity: 1.0, ambient: 0.0 };
        let img = Renderer::new().render(&m, &cam, &light, [0.0; 3], 16, 16);
        assert_eq!(&img.data[(15 * 16 + 8) * 3..(15 * 16 + 8) * 3 + 3], [255, 255, 255]);
    }
}
