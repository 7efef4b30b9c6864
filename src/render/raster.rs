//! A deterministic CPU splat rasterizer: every point is an oriented disk (its normal, a radius
//! from the local spacing) seen by an orthographic camera, depth-tested, so that a cloud reads
//! as a surface without holes. No GPU, no randomness, one thread: the same input gives the same
//! pixels on every machine.

use glam::Vec3;

/// What to draw: positions with their normals, linear RGB colours and one disk radius.
#[derive(Debug, Clone, Copy)]
pub struct Splats<'a> {
    pub positions: &'a [Vec3],
    pub normals: &'a [Vec3],
    pub colors: &'a [Vec3],
    /// World units.
    pub radius: f32,
}

/// Where the camera looks from, around the cloud's centre.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct View {
    pub name: &'static str,
    /// Degrees around the up axis, 0 looking along -z (from +z) with y up.
    pub azimuth: f32,
    /// Degrees above the horizontal plane.
    pub elevation: f32,
}

impl View {
    /// The named views `--views` takes.
    pub const ALL: [View; 5] = [
        View {
            name: "front",
            azimuth: 0.0,
            elevation: 0.0,
        },
        View {
            name: "side",
            azimuth: 90.0,
            elevation: 0.0,
        },
        View {
            name: "back",
            azimuth: 180.0,
            elevation: 0.0,
        },
        View {
            name: "top",
            azimuth: 0.0,
            elevation: 89.0,
        },
        View {
            name: "iso",
            azimuth: 35.0,
            elevation: 25.0,
        },
    ];

    pub fn from_name(name: &str) -> Option<View> {
        View::ALL.iter().copied().find(|v| v.name == name)
    }
}

/// An RGB image, 8 bits a channel, sRGB.
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    pub width: u32,
    pub height: u32,
    pub rgb: Vec<u8>,
}

impl Image {
    pub fn filled(width: u32, height: u32, rgb: [u8; 3]) -> Image {
        let n = width as usize * height as usize;
        Image {
            width,
            height,
            rgb: rgb.iter().copied().cycle().take(n * 3).collect(),
        }
    }

    pub fn pixel(&self, x: u32, y: u32) -> [u8; 3] {
        let i = (y as usize * self.width as usize + x as usize) * 3;
        [self.rgb[i], self.rgb[i + 1], self.rgb[i + 2]]
    }

    /// Fills the `w` x `h` rectangle whose top-left corner is (`x`, `y`), clipped to this image.
    pub fn fill_rect(&mut self, x: u32, y: u32, w: u32, h: u32, rgb: [u8; 3]) {
        for py in y..y.saturating_add(h).min(self.height) {
            for px in x..x.saturating_add(w).min(self.width) {
                let i = (py as usize * self.width as usize + px as usize) * 3;
                self.rgb[i..i + 3].copy_from_slice(&rgb);
            }
        }
    }

    /// Copies `tile` with its top-left corner at (`x`, `y`), clipped to this image.
    pub fn blit(&mut self, tile: &Image, x: u32, y: u32) {
        for ty in 0..tile.height {
            let dy = y + ty;
            if dy >= self.height {
                break;
            }
            let w = tile.width.min(self.width.saturating_sub(x)) as usize;
            let src = ty as usize * tile.width as usize * 3;
            let dst = (dy as usize * self.width as usize + x as usize) * 3;
            self.rgb[dst..dst + w * 3].copy_from_slice(&tile.rgb[src..src + w * 3]);
        }
    }
}

/// The background: a neutral mid grey, so that both dark AO and white unoccluded points stand
/// out.
pub const BACKGROUND: [u8; 3] = [64, 68, 76];

/// Edge-on disks are drawn as if tilted at least this far towards the camera (the cosine of
/// the tilt): a disk seen exactly edge-on would cover a line; this keeps a silhouette closed.
const MIN_FACING: f32 = 0.25;

/// The camera's axes for `view` with `up` the world's up axis: right, up, and the direction
/// towards the camera.
pub fn camera(view: View, up: Vec3) -> (Vec3, Vec3, Vec3) {
    let (az, el) = (view.azimuth.to_radians(), view.elevation.to_radians());
    // In a y-up frame: from +z at azimuth 0, turning towards +x.
    let towards_y = Vec3::new(el.cos() * az.sin(), el.sin(), el.cos() * az.cos());
    let towards = if up.z.abs() > 0.5 {
        // z up: the same orbit with y and z exchanged (front looks along +y).
        Vec3::new(towards_y.x, -towards_y.z, towards_y.y)
    } else {
        towards_y
    };
    let right = up.cross(towards).try_normalize().unwrap_or(Vec3::X);
    let cam_up = towards.cross(right);
    (right, cam_up, towards)
}

/// Draws `splats` seen from `view` into a `width` x `height` image; the cloud's bounding sphere
/// fills the shorter side with a margin.
pub fn render(splats: &Splats<'_>, view: View, up: Vec3, width: u32, height: u32) -> Image {
    let mut image = Image::filled(width, height, BACKGROUND);
    let n = splats.positions.len();
    if n == 0 || width == 0 || height == 0 {
        return image;
    }
    let (lo, hi) = splats.positions.iter().fold(
        (Vec3::splat(f32::MAX), Vec3::splat(f32::MIN)),
        |(lo, hi), p| (lo.min(*p), hi.max(*p)),
    );
    let center = (lo + hi) * 0.5;
    let sphere = ((hi - lo).length() * 0.5 + splats.radius).max(f32::MIN_POSITIVE);
    let scale = width.min(height) as f32 / (2.2 * sphere);
    let (right, cam_up, towards) = camera(view, up);
    let mut depth = vec![f32::NEG_INFINITY; width as usize * height as usize];
    let r = splats.radius.max(0.0);
    let r_px = r * scale;
    for i in 0..n {
        let p = splats.positions[i] - center;
        let (x, y, z) = (p.dot(right), p.dot(cam_up), p.dot(towards));
        let normal = splats.normals.get(i).copied().unwrap_or(towards);
        let (mut nx, mut ny, mut nz) = (normal.dot(right), normal.dot(cam_up), normal.dot(towards));
        // Two-sided: a disk facing away is the same disk.
        if nz < 0.0 {
            (nx, ny, nz) = (-nx, -ny, -nz);
        }
        let nz = nz.max(MIN_FACING);
        let px = width as f32 * 0.5 + x * scale;
        let py = height as f32 * 0.5 - y * scale;
        let rgb = to_srgb8(splats.colors.get(i).copied().unwrap_or(Vec3::ONE));
        let x0 = (px - r_px).floor().max(0.0) as u32;
        let y0 = (py - r_px).floor().max(0.0) as u32;
        let x1 = ((px + r_px).ceil().max(0.0) as u32).min(width);
        let y1 = ((py + r_px).ceil().max(0.0) as u32).min(height);
        // A disk under a pixel still covers that pixel.
        let r2 = r * r + 0.25 / (scale * scale);
        for j in y0..y1.max(y0 + u32::from(y0 < height)) {
            for k in x0..x1.max(x0 + u32::from(x0 < width)) {
                let dx = (k as f32 + 0.5 - px) / scale;
                let dy = (py - (j as f32 + 0.5)) / scale;
                // The disk's plane under this pixel.
                let dz = -(nx * dx + ny * dy) / nz;
                if dx * dx + dy * dy + dz * dz > r2 {
                    continue;
                }
                let d = z + dz;
                let at = j as usize * width as usize + k as usize;
                if d > depth[at] {
                    depth[at] = d;
                    image.rgb[at * 3..at * 3 + 3].copy_from_slice(&rgb);
                }
            }
        }
    }
    image
}

/// Linear RGB in [0, 1] to 8-bit sRGB.
pub fn to_srgb8(linear: Vec3) -> [u8; 3] {
    let encode = |c: f32| {
        let c = c.clamp(0.0, 1.0);
        let s = if c <= 0.003_130_8 {
            12.92 * c
        } else {
            1.055 * c.powf(1.0 / 2.4) - 0.055
        };
        (s * 255.0).round() as u8
    };
    [encode(linear.x), encode(linear.y), encode(linear.z)]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plane(n: usize) -> (Vec<Vec3>, Vec<Vec3>) {
        let mut p = Vec::new();
        for i in 0..n {
            for j in 0..n {
                p.push(Vec3::new(i as f32 / n as f32, j as f32 / n as f32, 0.0));
            }
        }
        let normals = vec![Vec3::Z; p.len()];
        (p, normals)
    }

    #[test]
    fn a_dense_plane_facing_the_camera_leaves_no_hole_inside_its_outline() {
        let (p, n) = plane(40);
        let c = vec![Vec3::ONE; p.len()];
        let s = Splats {
            positions: &p,
            normals: &n,
            colors: &c,
            radius: 0.75 / 40.0,
        };
        let img = render(&s, View::ALL[0], Vec3::Y, 200, 200);
        // The square spans about 200 / (2.2 * 0.71) = 128 px around the centre.
        for y in 50..150 {
            for x in 50..150 {
                assert_eq!(img.pixel(x, y), [255, 255, 255], "hole at {x},{y}");
            }
        }
        assert_eq!(img.pixel(2, 2), BACKGROUND);
    }

    #[test]
    fn the_nearer_point_wins_the_depth_test_whatever_the_order() {
        let p = [Vec3::new(0.0, 0.0, 0.0), Vec3::new(0.0, 0.0, 1.0)];
        let n = [Vec3::Z; 2];
        for (near, far) in [(0, 1), (1, 0)] {
            let mut c = [Vec3::ZERO; 2];
            c[1] = Vec3::ONE; // the point at z = 1 is nearer a camera at +z
            let (pp, cc) = if near == 0 {
                ([p[0], p[1]], [c[0], c[1]])
            } else {
                ([p[1], p[0]], [c[1], c[0]])
            };
            let _ = far;
            let s = Splats {
                positions: &pp,
                normals: &n,
                colors: &cc,
                radius: 0.2,
            };
            let img = render(&s, View::ALL[0], Vec3::Y, 64, 64);
            assert_eq!(img.pixel(32, 32), [255, 255, 255]);
        }
    }

    #[test]
    fn srgb_encoding_matches_the_standard_at_its_anchors() {
        assert_eq!(to_srgb8(Vec3::ZERO), [0, 0, 0]);
        assert_eq!(to_srgb8(Vec3::ONE), [255, 255, 255]);
        // Linear 0.214 is sRGB 0.4997: 127 of 255.
        assert_eq!(to_srgb8(Vec3::splat(0.214))[0], 127);
        assert_eq!(to_srgb8(Vec3::splat(0.2159))[0], 128);
        assert_eq!(to_srgb8(Vec3::splat(2.0)), [255, 255, 255]);
    }

    #[test]
    fn every_named_view_looks_at_the_cloud() {
        let (p, n) = plane(10);
        let c = vec![Vec3::ONE; p.len()];
        let s = Splats {
            positions: &p,
            normals: &n,
            colors: &c,
            radius: 0.08,
        };
        for up in [Vec3::Y, Vec3::Z] {
            for v in View::ALL {
                let img = render(&s, v, up, 64, 64);
                let drawn = img.rgb.chunks(3).filter(|px| *px != BACKGROUND).count();
                assert!(drawn > 0, "{} with up {up}: nothing drawn", v.name);
            }
        }
    }
}
