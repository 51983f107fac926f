//! Scenes drawn for people: meshes placed in the world, seen by a few cameras around them.
//!
//! The engine's rasterizer ([`crate::kernels::raster`]) gives per view the nearest surface's
//! depth and which part it belongs to; shading comes from that depth image alone: each pixel is
//! back-projected into the camera frame, its normal is the cross product of its neighbours'
//! differences (neighbours of the same part only, so edges stay crisp), and a light above the
//! camera's left shoulder gives a Lambertian intensity. Part boundaries get a dark outline, so a
//! hand's links read apart. Markers (contact points, penetrating points) are projected after it:
//! a filled disc where the surface does not hide them, a ring where it does.
//!
//! World frame z up (gravity −z), metres, as everywhere in the engine. A [`View`] looks at the
//! scene's centre from an azimuth about +z (0°: the camera on +x, looking along −x) and an
//! elevation above the horizon.

use glam::{DAffine3, DVec3, Vec3};

use crate::error::{Error, Result};
use crate::geom::TriMesh;
use crate::io::Image8;
use crate::kernels::raster::{Camera, Instance, MeshSet, rasterize};
use crate::robot::RobotModel;

/// Background grey of pictures.
pub const BACKGROUND: [u8; 3] = [246, 246, 246];
/// The colour objects are drawn in (a light wood tone, apart from every link colour).
pub const OBJECT_COLOUR: [u8; 3] = [214, 180, 120];
/// Link colours, in turn; chosen to differ in hue from each other and from [`OBJECT_COLOUR`].
pub const LINK_COLOURS: [[u8; 3]; 8] = [
    [90, 120, 200],
    [120, 170, 230],
    [150, 110, 200],
    [80, 160, 170],
    [110, 100, 160],
    [70, 140, 220],
    [160, 150, 220],
    [60, 110, 150],
];
/// Marker colour of hand points touching the object.
pub const TOUCH_COLOUR: [u8; 3] = [30, 170, 60];
/// Marker colour of hand points inside the object.
pub const INSIDE_COLOUR: [u8; 3] = [220, 30, 30];

/// Horizontal field of view of every camera, degrees.
const FIELD_OF_VIEW_DEG: f64 = 40.0;
/// A marker counts as seen where it lies at most this far behind the drawn surface, m.
const MARKER_DEPTH_SLACK: f32 = 0.003;

/// One mesh placed in the scene.
#[derive(Clone, Debug)]
struct Part {
    mesh: usize,
    world_T_mesh: DAffine3,
    colour: [u8; 3],
    /// The mesh's bounding box in its own frame.
    bounds: (Vec3, Vec3),
}

/// A point to mark, world frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Marker {
    /// Where, world frame, m.
    pub position: DVec3,
    /// Fill colour.
    pub colour: [u8; 3],
    /// Radius, pixels.
    pub radius: f32,
}

/// The links of a robot in a [`Scene`]: which part draws which link.
#[derive(Clone, Debug)]
pub struct RobotParts {
    /// `(link index, part index)` for every link with geometry.
    links: Vec<(usize, usize)>,
}

/// Meshes placed in the world, and markers.
#[derive(Clone, Debug, Default)]
pub struct Scene {
    meshes: MeshSet,
    parts: Vec<Part>,
    /// Points to mark.
    pub markers: Vec<Marker>,
}

/// Where a camera looks from.
#[derive(Clone, Debug, PartialEq)]
pub struct View {
    /// Angle about +z of the camera's position seen from the scene's centre, degrees (0: on +x).
    pub azimuth_deg: f64,
    /// Height of the camera above the scene's horizon, degrees (90: straight down).
    pub elevation_deg: f64,
    /// Caption.
    pub label: String,
}

impl View {
    /// `count` views (1…8): three-quarter views at 25° elevation spread evenly around the scene,
    /// the fourth (and eighth) from nearly above.
    pub fn around(count: usize) -> Result<Vec<View>> {
        if !(1..=8).contains(&count) {
            return Err(Error::InvalidSetting {
                name: "views".into(),
                value: count.to_string(),
                expected: "1 to 8".into(),
            });
        }
        let sides = if count >= 4 { count - count / 4 } else { count };
        let mut views: Vec<View> = (0..sides)
            .map(|k| {
                let azimuth = -60.0 + 360.0 * k as f64 / sides as f64;
                View { azimuth_deg: azimuth, elevation_deg: 25.0, label: format!("az {azimuth:.0}°") }
            })
            .collect();
        for k in 0..count - sides {
            let azimuth = -60.0 + 180.0 * k as f64;
            views.push(View { azimuth_deg: azimuth, elevation_deg: 80.0, label: "from above".into() });
        }
        Ok(views)
    }

    /// The camera's position for a scene framed by `framing`, and `cam_T_world` (OpenCV camera
    /// frame: x right, y down, z forward).
    fn cam_T_world(&self, framing: &Framing) -> DAffine3 {
        let (az, el) = (self.azimuth_deg.to_radians(), self.elevation_deg.to_radians());
        let towards_camera = DVec3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin());
        let distance = framing.radius / (0.5 * FIELD_OF_VIEW_DEG.to_radians()).sin();
        let eye = framing.centre + towards_camera * distance;
        let forward = -towards_camera;
        // Straight down: the picture's up is the view's azimuth direction instead of +z.
        let up_hint = if el.cos() < 1e-3 { DVec3::new(az.cos(), az.sin(), 0.0) } else { DVec3::Z };
        let right = forward.cross(up_hint).normalize();
        let down = forward.cross(right);
        let rotation = glam::DMat3::from_cols(right, down, forward).transpose();
        DAffine3 { matrix3: rotation, translation: -(rotation * eye) }
    }
}

/// The pinhole camera of a `size`-pixel square picture of `framing`.
fn camera(framing: &Framing, size: u32) -> Camera {
    let focal = (0.5 * f64::from(size) / (0.5 * FIELD_OF_VIEW_DEG.to_radians()).tan()) as f32;
    let centre = 0.5 * size as f32;
    let near = (0.01 * framing.radius).max(1e-4) as f32;
    Camera { fx: focal, fy: focal, cx: centre, cy: centre, width: size, height: size, near }
}

impl View {
    /// Where `world` (m) appears in this view's `size`-pixel picture of `framing`: pixel
    /// coordinates (x right, y down) and depth (m); `None` behind the camera.
    pub fn project(&self, framing: &Framing, size: u32, world: DVec3) -> Option<(f64, f64, f64)> {
        let camera = camera(framing, size);
        let p = self.cam_T_world(framing).transform_point3(world);
        (p.z > f64::from(camera.near)).then(|| {
            (
                f64::from(camera.fx) * p.x / p.z + f64::from(camera.cx),
                f64::from(camera.fy) * p.y / p.z + f64::from(camera.cy),
                p.z,
            )
        })
    }
}

/// What the cameras look at: a sphere holding the scene.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Framing {
    /// Centre, world, m.
    pub centre: DVec3,
    /// Radius, m (> 0).
    pub radius: f64,
}

impl Scene {
    /// An empty scene.
    pub fn new() -> Scene {
        Scene::default()
    }

    /// Adds `mesh` (its own frame) at `world_T_mesh` in `colour`; returns its part index.
    /// Errors: a mesh that does not validate.
    pub fn add_mesh(&mut self, mesh: &TriMesh, world_T_mesh: DAffine3, colour: [u8; 3]) -> Result<usize> {
        let index = self.meshes.add(mesh)?;
        self.parts.push(Part { mesh: index, world_T_mesh, colour, bounds: mesh.bounds() });
        Ok(self.parts.len() - 1)
    }

    /// Adds every link of `model` that has geometry (visual, else collision), each link in its own
    /// colour, placed at configuration `q` (the model's actuated joints).
    pub fn add_robot(&mut self, model: &RobotModel, q: &[f64]) -> Result<RobotParts> {
        let mut links = Vec::new();
        for (l, link) in model.links.iter().enumerate() {
            let chosen = if link.visuals.is_empty() { &link.collisions } else { &link.visuals };
            let mut mesh = TriMesh::default();
            for geometry in chosen {
                mesh.append(&geometry.shape.to_mesh().transformed(Vec3::ONE, &geometry.origin));
            }
            if mesh.triangles.is_empty() {
                continue;
            }
            let colour = LINK_COLOURS[links.len() % LINK_COLOURS.len()];
            links.push((l, self.add_mesh(&mesh, DAffine3::IDENTITY, colour)?));
        }
        if links.is_empty() {
            return Err(Error::Empty { what: format!("geometry of robot {:?}", model.name) });
        }
        let parts = RobotParts { links };
        self.pose_robot(&parts, model, q)?;
        Ok(parts)
    }

    /// Moves the links of `parts` (added from `model`) to configuration `q`. Errors: `q` of the
    /// wrong length or not finite.
    pub fn pose_robot(&mut self, parts: &RobotParts, model: &RobotModel, q: &[f64]) -> Result<()> {
        if q.len() != model.actuated_len() || q.iter().any(|v| !v.is_finite()) {
            return Err(Error::InvalidValue {
                what: format!("configuration of robot {:?}", model.name),
                problem: format!("{} values, finite, expected {}", q.len(), model.actuated_len()),
            });
        }
        let poses = model.forward(q);
        for &(link, part) in &parts.links {
            self.parts[part].world_T_mesh = poses[link];
        }
        Ok(())
    }

    /// Moves part `part` to `world_T_mesh`.
    pub fn place(&mut self, part: usize, world_T_mesh: DAffine3) {
        self.parts[part].world_T_mesh = world_T_mesh;
    }

    /// The sphere about the world bounding box of every part (`None` for an empty scene).
    pub fn framing(&self) -> Option<Framing> {
        let mut low = DVec3::splat(f64::INFINITY);
        let mut high = DVec3::splat(f64::NEG_INFINITY);
        for part in &self.parts {
            let (a, b) = (part.bounds.0.as_dvec3(), part.bounds.1.as_dvec3());
            for k in 0..8 {
                let corner = DVec3::new(
                    if k & 1 == 0 { a.x } else { b.x },
                    if k & 2 == 0 { a.y } else { b.y },
                    if k & 4 == 0 { a.z } else { b.z },
                );
                let p = part.world_T_mesh.transform_point3(corner);
                low = low.min(p);
                high = high.max(p);
            }
        }
        let centre = 0.5 * (low + high);
        let radius = 0.5 * (high - low).length();
        (radius.is_finite() && radius > 0.0).then_some(Framing { centre, radius })
    }

    /// Renders the scene from each of `views` as a `size × size` RGB picture on `backend`, framed by
    /// `framing`. Errors: an empty scene, a size outside 16…4096 pixels, rasteriser errors.
    pub fn render(
        &self,
        backend: &crate::Backend,
        views: &[View],
        framing: &Framing,
        size: u32,
    ) -> Result<Vec<Image8>> {
        if self.parts.is_empty() {
            return Err(Error::Empty { what: "scene to draw".into() });
        }
        if !(16..=4096).contains(&size) {
            return Err(Error::InvalidSetting {
                name: "picture size".into(),
                value: size.to_string(),
                expected: "16 to 4096 pixels".into(),
            });
        }
        let camera = camera(framing, size);
        let cams: Vec<DAffine3> = views.iter().map(|v| v.cam_T_world(framing)).collect();
        let renders = rasterize(backend, &camera, views.len() as u32, &self.meshes, &self.instances(&cams))?;
        let pixels = (size * size) as usize;
        Ok(cams
            .iter()
            .enumerate()
            .map(|(v, cam_T_world)| {
                let depth = &renders.depth[v * pixels..(v + 1) * pixels];
                let ids = &renders.ids[v * pixels..(v + 1) * pixels];
                let mut image = self.shade(&camera, depth, ids);
                self.draw_markers(&mut image, &camera, cam_T_world, depth);
                image
            })
            .collect())
    }

    /// Every part in every view of `cams` (`cam_T_world` each); part `p` has id `p + 1`.
    fn instances(&self, cams: &[DAffine3]) -> Vec<Instance> {
        cams.iter()
            .enumerate()
            .flat_map(|(v, cam_T_world)| {
                self.parts.iter().enumerate().map(move |(p, part)| Instance {
                    view: v as u32,
                    mesh: part.mesh,
                    id: p as u32 + 1,
                    cam_T_mesh: affine_f32(&(*cam_T_world * part.world_T_mesh)),
                })
            })
            .collect()
    }

    /// Of `candidates`, the view in which part `part` covers the most pixels (ties: the first),
    /// judged on small renders: the side from which a hand hides the object least.
    pub fn clearest_view(
        &self,
        backend: &crate::Backend,
        candidates: &[View],
        framing: &Framing,
        part: usize,
    ) -> Result<View> {
        const SIZE: u32 = 64;
        let first = candidates.first().ok_or_else(|| Error::Empty { what: "candidate views".into() })?;
        let camera = camera(framing, SIZE);
        let cams: Vec<DAffine3> = candidates.iter().map(|v| v.cam_T_world(framing)).collect();
        let renders = rasterize(backend, &camera, cams.len() as u32, &self.meshes, &self.instances(&cams))?;
        let pixels = (SIZE * SIZE) as usize;
        let seen =
            |v: usize| renders.ids[v * pixels..(v + 1) * pixels].iter().filter(|&&id| id == part as u32 + 1).count();
        let best = (0..candidates.len()).max_by_key(|&v| (seen(v), std::cmp::Reverse(v))).unwrap_or(0);
        Ok(candidates.get(best).unwrap_or(first).clone())
    }

    fn shade(&self, camera: &Camera, depth: &[f32], ids: &[u32]) -> Image8 {
        let (w, h) = (camera.width as usize, camera.height as usize);
        let mut image =
            Image8 { width: camera.width, height: camera.height, channels: 3, data: BACKGROUND.repeat(w * h) };
        let point = |i: usize, j: usize| {
            let d = depth[j * w + i];
            Vec3::new(d * (i as f32 + 0.5 - camera.cx) / camera.fx, d * (j as f32 + 0.5 - camera.cy) / camera.fy, d)
        };
        // Towards the light, above the camera's left shoulder (camera frame: x right, y down).
        let light = Vec3::new(-0.35, -0.6, -1.0).normalize();
        for j in 0..h {
            for i in 0..w {
                let id = ids[j * w + i];
                if id == 0 {
                    continue;
                }
                let same = |a: usize, b: usize| ids[b * w + a] == id;
                let here = point(i, j);
                let along = |forward: Option<(usize, usize)>, backward: Option<(usize, usize)>| match (
                    forward.filter(|&(a, b)| same(a, b)),
                    backward.filter(|&(a, b)| same(a, b)),
                ) {
                    (Some(f), Some(b)) => point(f.0, f.1) - point(b.0, b.1),
                    (Some(f), None) => point(f.0, f.1) - here,
                    (None, Some(b)) => here - point(b.0, b.1),
                    (None, None) => Vec3::ZERO,
                };
                let dx = along((i + 1 < w).then_some((i + 1, j)), i.checked_sub(1).map(|a| (a, j)));
                let dy = along((j + 1 < h).then_some((i, j + 1)), j.checked_sub(1).map(|b| (i, b)));
                let mut normal = dy.cross(dx).normalize_or_zero();
                if normal == Vec3::ZERO {
                    normal = -here.normalize_or_zero();
                }
                if normal.dot(here) > 0.0 {
                    normal = -normal; // face the camera
                }
                let intensity = 0.35 + 0.65 * normal.dot(light).max(0.0);
                let edge = [(1i64, 0i64), (-1, 0), (0, 1), (0, -1)].iter().any(|&(di, dj)| {
                    let (a, b) = (i as i64 + di, j as i64 + dj);
                    a >= 0
                        && b >= 0
                        && (a as usize) < w
                        && (b as usize) < h
                        && ids[b as usize * w + a as usize] != id
                        && (ids[b as usize * w + a as usize] == 0 || depth[b as usize * w + a as usize] > here.z)
                });
                let shade = if edge { 0.55 * intensity } else { intensity };
                let colour = self.parts[id as usize - 1].colour;
                let k = 3 * (j * w + i);
                for (out, c) in image.data[k..k + 3].iter_mut().zip(colour) {
                    *out = (f32::from(c) * shade).round().clamp(0.0, 255.0) as u8;
                }
            }
        }
        image
    }

    fn draw_markers(&self, image: &mut Image8, camera: &Camera, cam_T_world: &DAffine3, depth: &[f32]) {
        let w = camera.width as usize;
        let mut placed: Vec<(f32, f32, f32, &Marker)> = self
            .markers
            .iter()
            .filter_map(|m| {
                let p = cam_T_world.transform_point3(m.position).as_vec3();
                (p.z > camera.near)
                    .then(|| (p.z, camera.fx * p.x / p.z + camera.cx, camera.fy * p.y / p.z + camera.cy, m))
            })
            .collect();
        // Far ones first, so near markers are drawn over them.
        placed.sort_by(|a, b| b.0.total_cmp(&a.0));
        for (z, u, v, marker) in placed {
            let (i, j) = (u.floor(), v.floor());
            if i < 0.0 || j < 0.0 || i >= camera.width as f32 || j >= camera.height as f32 {
                continue;
            }
            let surface = depth[j as usize * w + i as usize];
            let seen = surface == 0.0 || z <= surface + MARKER_DEPTH_SLACK;
            disc(image, u, v, marker.radius, marker.colour, seen);
        }
    }
}

/// A filled disc of `radius` pixels at `(u, v)` with a dark rim; only the rim (in `colour`) when
/// not `filled`.
fn disc(image: &mut Image8, u: f32, v: f32, radius: f32, colour: [u8; 3], filled: bool) {
    let r = radius.max(1.0);
    let reach = r.ceil() as i64 + 1;
    for dj in -reach..=reach {
        for di in -reach..=reach {
            let (x, y) = (u.floor() as i64 + di, v.floor() as i64 + dj);
            if x < 0 || y < 0 || x >= i64::from(image.width) || y >= i64::from(image.height) {
                continue;
            }
            let distance = ((x as f32 + 0.5 - u).powi(2) + (y as f32 + 0.5 - v).powi(2)).sqrt();
            let ink = if distance <= r - 1.0 {
                if filled { Some(colour) } else { None }
            } else if distance <= r + 0.5 {
                Some(if filled { [20, 20, 20] } else { colour })
            } else {
                None
            };
            if let Some(ink) = ink {
                let k = 3 * (y as usize * image.width as usize + x as usize);
                image.data[k..k + 3].copy_from_slice(&ink);
            }
        }
    }
}

fn affine_f32(pose: &DAffine3) -> glam::Affine3A {
    glam::Affine3A::from_mat3_translation(pose.matrix3.as_mat3(), pose.translation.as_vec3())
}

/// Pictures side by side, `columns` to a row, each with its caption drawn in its top-left
/// corner, and a `title` line above them all (none if empty). All pictures must have the same
/// size; errors otherwise, or for none.
pub fn contact_sheet(pictures: &[(Image8, String)], columns: usize, title: &str) -> Result<Image8> {
    let Some((first, _)) = pictures.first() else {
        return Err(Error::Empty { what: "pictures for a sheet".into() });
    };
    let (w, h) = (first.width as usize, first.height as usize);
    if let Some((other, _)) =
        pictures.iter().find(|(p, _)| (p.width, p.height, p.channels) != (first.width, first.height, 3))
    {
        return Err(Error::InvalidValue {
            what: "pictures for a sheet".into(),
            problem: format!("{} x {} beside {w} x {h} (RGB, all one size)", other.width, other.height),
        });
    }
    let columns = columns.clamp(1, pictures.len());
    let rows = pictures.len().div_ceil(columns);
    let gap = 4usize;
    let title_height = if title.is_empty() { 0 } else { 26 };
    let width = columns * w + (columns + 1) * gap;
    let height = title_height + rows * h + (rows + 1) * gap;
    let mut sheet =
        Image8 { width: width as u32, height: height as u32, channels: 3, data: vec![255; width * height * 3] };
    for (k, (picture, caption)) in pictures.iter().enumerate() {
        let (x0, y0) = (gap + (k % columns) * (w + gap), title_height + gap + (k / columns) * (h + gap));
        for row in 0..h {
            let from = &picture.data[3 * row * w..3 * (row + 1) * w];
            let at = 3 * ((y0 + row) * width + x0);
            sheet.data[at..at + 3 * w].copy_from_slice(from);
        }
        if !caption.is_empty() {
            super::text::draw_label(&mut sheet, (x0 + 6) as f32, (y0 + 5) as f32, caption, 13.0);
        }
    }
    if !title.is_empty() {
        super::text::draw_text(&mut sheet, gap as f32 + 2.0, 5.0, title, 15.0, [10, 10, 10]);
    }
    Ok(sheet)
}

/// `image` shrunk by an integer `factor` (box filter), e.g. capture frames for a sheet.
pub fn shrink(image: &Image8, factor: u32) -> Image8 {
    let factor = factor.max(1);
    let (w, h) = ((image.width / factor).max(1), (image.height / factor).max(1));
    let channels = image.channels as usize;
    let mut data = vec![0u8; (w * h) as usize * 3];
    for y in 0..h {
        for x in 0..w {
            let mut sum = [0u32; 3];
            let mut n = 0;
            for dy in 0..factor {
                for dx in 0..factor {
                    let (sx, sy) = (x * factor + dx, y * factor + dy);
                    if sx < image.width && sy < image.height {
                        let k = channels * (sy * image.width + sx) as usize;
                        for (c, s) in sum.iter_mut().enumerate() {
                            *s += u32::from(image.data[k + c.min(channels - 1)]);
                        }
                        n += 1;
                    }
                }
            }
            let k = 3 * (y * w + x) as usize;
            for c in 0..3 {
                data[k + c] = (sum[c] / n.max(1)) as u8;
            }
        }
    }
    Image8 { width: w, height: h, channels: 3, data }
}
