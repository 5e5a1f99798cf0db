//! Depth-buffered triangle rasterizer into a G-buffer (deferred shading): per pixel the inverse
//! depth, the object id, a material + colour word and two perspective-correct attributes.
//! Single-threaded and branch-for-branch deterministic.

use crate::math::V3;
use crate::rng::ffloor;

/// Near clipping plane in metres (camera z).
pub const NEAR: f32 = 0.08;

/// A triangle in camera space (x right, y down, z forward).
#[derive(Debug, Clone, Copy)]
pub struct Tri {
    pub p: [V3; 3],
    /// Two attributes per vertex (road s/d, facade u/v, ...), interpolated perspective-correctly.
    pub a: [[f32; 2]; 3],
    /// Material in the low 8 bits, RGB colour in the upper 24.
    pub mc: u32,
    pub id: u16,
}

#[inline]
pub fn pack(mat: u8, col: [u8; 3]) -> u32 {
    mat as u32 | (col[0] as u32) << 8 | (col[1] as u32) << 16 | (col[2] as u32) << 24
}

pub struct GBuffer {
    pub w: usize,
    pub h: usize,
    /// 1/z; 0 where nothing was drawn (sky or background ground).
    pub iz: Vec<f32>,
    pub id: Vec<u16>,
    pub mc: Vec<u32>,
    pub attr: Vec<[f32; 2]>,
    fx: f32,
    fy: f32,
    cx: f32,
    cy: f32,
}

#[derive(Clone, Copy)]
struct SV {
    x: f32,
    y: f32,
    iz: f32,
    a0: f32,
    a1: f32,
}

impl GBuffer {
    pub fn new(w: usize, h: usize, fx: f32, fy: f32, cx: f32, cy: f32) -> GBuffer {
        let n = w * h;
        GBuffer {
            w,
            h,
            iz: vec![0.0; n],
            id: vec![0; n],
            mc: vec![0; n],
            attr: vec![[0.0; 2]; n],
            fx,
            fy,
            cx,
            cy,
        }
    }

    pub fn clear(&mut self) {
        self.iz.fill(0.0);
        self.id.fill(0);
        self.mc.fill(0);
    }

    pub fn draw(&mut self, t: &Tri) {
        let inside = [t.p[0].z >= NEAR, t.p[1].z >= NEAR, t.p[2].z >= NEAR];
        let n_in = inside.iter().filter(|&&b| b).count();
        if n_in == 0 {
            return;
        }
        // Quick reject: all vertices beyond one side plane of the frustum.
        let (w, h) = (self.w as f32, self.h as f32);
        let xr = (w - self.cx) / self.fx;
        let xl = -self.cx / self.fx;
        let yb = (h - self.cy) / self.fy;
        let yt = -self.cy / self.fy;
        if t.p.iter().all(|p| p.x > xr * p.z)
            || t.p.iter().all(|p| p.x < xl * p.z)
            || t.p.iter().all(|p| p.y > yb * p.z)
            || t.p.iter().all(|p| p.y < yt * p.z)
        {
            return;
        }
        if n_in == 3 {
            let v = [
                self.project(t.p[0], t.a[0]),
                self.project(t.p[1], t.a[1]),
                self.project(t.p[2], t.a[2]),
            ];
            self.raster(v[0], v[1], v[2], t.mc, t.id);
            return;
        }
        // Clip against the near plane (Sutherland-Hodgman with one plane): 3 or 4 vertices.
        let mut poly: [(V3, [f32; 2]); 4] = [(V3::default(), [0.0; 2]); 4];
        let mut n = 0;
        for i in 0..3 {
            let j = (i + 1) % 3;
            let (pi, pj) = (t.p[i], t.p[j]);
            if inside[i] {
                poly[n] = (pi, t.a[i]);
                n += 1;
            }
            if inside[i] != inside[j] {
                let f = (NEAR - pi.z) / (pj.z - pi.z);
                let p = pi + (pj - pi) * f;
                let a = [
                    t.a[i][0] + (t.a[j][0] - t.a[i][0]) * f,
                    t.a[i][1] + (t.a[j][1] - t.a[i][1]) * f,
                ];
                poly[n] = (V3 { z: NEAR, ..p }, a);
                n += 1;
            }
        }
        let v0 = self.project(poly[0].0, poly[0].1);
        for k in 1..n - 1 {
            let v1 = self.project(poly[k].0, poly[k].1);
            let v2 = self.project(poly[k + 1].0, poly[k + 1].1);
            self.raster(v0, v1, v2, t.mc, t.id);
        }
    }

    #[inline]
    fn project(&self, p: V3, a: [f32; 2]) -> SV {
        let iz = 1.0 / p.z;
        SV {
            x: self.cx + self.fx * p.x * iz,
            y: self.cy + self.fy * p.y * iz,
            iz,
            a0: a[0] * iz,
            a1: a[1] * iz,
        }
    }

    fn raster(&mut self, v0: SV, mut v1: SV, mut v2: SV, mc: u32, id: u16) {
        let mut area = (v1.x - v0.x) * (v2.y - v0.y) - (v2.x - v0.x) * (v1.y - v0.y);
        if !area.is_finite() || area.abs() < 1e-8 {
            return;
        }
        if area < 0.0 {
            std::mem::swap(&mut v1, &mut v2);
            area = -area;
        }
        let minx = ffloor(v0.x.min(v1.x).min(v2.x)).max(0.0) as i32;
        let maxx = ((ffloor(v0.x.max(v1.x).max(v2.x)) as i32) + 1).min(self.w as i32 - 1);
        let miny = ffloor(v0.y.min(v1.y).min(v2.y)).max(0.0) as i32;
        let maxy = ((ffloor(v0.y.max(v1.y).max(v2.y)) as i32) + 1).min(self.h as i32 - 1);
        if minx > maxx || miny > maxy {
            return;
        }
        // Edge functions e_k(p) >= 0 inside; e0 is opposite v0 (barycentric weight of v0).
        let edges = [(v1, v2), (v2, v0), (v0, v1)];
        let mut ea = [0.0f32; 3]; // d/dx
        let mut eb = [0.0f32; 3]; // d/dy
        let mut ec = [0.0f32; 3];
        for (k, (a, b)) in edges.iter().enumerate() {
            ea[k] = -(b.y - a.y);
            eb[k] = b.x - a.x;
            ec[k] = -(ea[k] * a.x + eb[k] * a.y);
        }
        let inv = 1.0 / area;
        // Plane equations of iz and the attributes over the screen.
        let plane = |f0: f32, f1: f32, f2: f32| -> (f32, f32, f32) {
            let a = (f0 * ea[0] + f1 * ea[1] + f2 * ea[2]) * inv;
            let b = (f0 * eb[0] + f1 * eb[1] + f2 * eb[2]) * inv;
            let c = (f0 * ec[0] + f1 * ec[1] + f2 * ec[2]) * inv;
            (a, b, c)
        };
        let pz = plane(v0.iz, v1.iz, v2.iz);
        let has_attr = (mc & 0xff) as u8 & crate::render::ATTR_FLAG != 0;
        let p0 = plane(v0.a0, v1.a0, v2.a0);
        let p1 = plane(v0.a1, v1.a1, v2.a1);
        let w = self.w;
        for y in miny..=maxy {
            let py = y as f32 + 0.5;
            // The covered span of this row: intersect the three half-lines e_k(x) >= 0.
            let mut lo = minx as f32 + 0.5;
            let mut hi = maxx as f32 + 0.5;
            let mut empty = false;
            for k in 0..3 {
                let c = eb[k] * py + ec[k];
                let a = ea[k];
                if a == 0.0 {
                    if c < 0.0 {
                        empty = true;
                    }
                } else {
                    let x = -c / a;
                    if a > 0.0 {
                        lo = lo.max(x);
                    } else {
                        hi = hi.min(x);
                    }
                }
            }
            if empty || lo > hi {
                continue;
            }
            // Pixel centres px + 0.5 in [lo, hi].
            let x0 = (-(ffloor(-(lo - 0.5))) as i32).max(minx);
            let x1 = (ffloor(hi - 0.5) as i32).min(maxx);
            if x0 > x1 {
                continue;
            }
            let row = y as usize * w;
            let mut z = pz.0 * (x0 as f32 + 0.5) + pz.1 * py + pz.2;
            for x in x0..=x1 {
                let i = row + x as usize;
                if z > self.iz[i] {
                    self.iz[i] = z;
                    self.id[i] = id;
                    self.mc[i] = mc;
                    if has_attr {
                        let fx = x as f32 + 0.5;
                        let r = 1.0 / z;
                        self.attr[i] = [
                            (p0.0 * fx + p0.1 * py + p0.2) * r,
                            (p1.0 * fx + p1.1 * py + p1.2) * r,
                        ];
                    }
                }
                z += pz.0;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::v3;

    #[test]
    fn nearer_wins_and_clipping_keeps_coverage() {
        let mut g = GBuffer::new(40, 30, 20.0, 20.0, 20.0, 15.0);
        let far = Tri {
            p: [
                v3(-5.0, -5.0, 10.0),
                v3(5.0, -5.0, 10.0),
                v3(0.0, 5.0, 10.0),
            ],
            a: [[0.0; 2]; 3],
            mc: 1,
            id: 1,
        };
        let near = Tri {
            p: [v3(-5.0, -5.0, 5.0), v3(5.0, -5.0, 5.0), v3(0.0, 5.0, 5.0)],
            a: [[0.0; 2]; 3],
            mc: 1,
            id: 2,
        };
        g.draw(&near);
        g.draw(&far);
        let c = 15 * 40 + 20;
        assert_eq!(g.id[c], 2);
        // A ground triangle crossing the near plane still covers the bottom rows.
        let mut g = GBuffer::new(40, 30, 20.0, 20.0, 20.0, 15.0);
        let ground = Tri {
            p: [v3(-3.0, 1.0, -2.0), v3(3.0, 1.0, -2.0), v3(0.0, 1.0, 50.0)],
            a: [[0.0; 2]; 3],
            mc: 1,
            id: 3,
        };
        g.draw(&ground);
        assert_eq!(g.id[29 * 40 + 20], 3);
        assert_eq!(g.id[5 * 40 + 20], 0);
    }
}
