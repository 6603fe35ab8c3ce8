//! Pictures of a run: the world with each robot's trajectory, and a merged map with robots.
//!
//! One pixel per grid cell, north up (the grid's last row on top), robots in the chart
//! palette ([`crate::plot::colour`]) so pictures and charts agree.

use crate::plot::colour;
use crate::world::{FREE, WALL, World};
use engine::grid::OccupancyGrid;
use image::{Rgb, RgbImage};
use nalgebra::Point2;

const WALL_RGB: Rgb<u8> = Rgb([0, 0, 0]);
const FREE_RGB: Rgb<u8> = Rgb([255, 255, 255]);
const OUTSIDE_RGB: Rgb<u8> = Rgb([205, 205, 205]);

/// A grid's cell picture: cell `(c, r)` at pixel `(c, height - 1 - r)`.
fn grid_picture(grid: &OccupancyGrid, shade: impl Fn(i8) -> Rgb<u8>) -> RgbImage {
    let (w, h) = (grid.width(), grid.height());
    let cells = grid.cells();
    RgbImage::from_fn(w, h, |x, y| {
        let row = h - 1 - y;
        shade(cells[(row * w + x) as usize])
    })
}

/// The pixel of a map-frame point, if inside.
fn pixel_of(grid: &OccupancyGrid, p: Point2<f64>) -> Option<(u32, u32)> {
    let (c, r) = grid.geometry().cell_of(p)?;
    Some((c, grid.height() - 1 - r))
}

/// Draws the segment between two map-frame points, one sample per half cell.
fn segment(img: &mut RgbImage, grid: &OccupancyGrid, a: Point2<f64>, b: Point2<f64>, c: Rgb<u8>) {
    let res = grid.geometry().res_m_per_cell();
    let n = (((b - a).norm() / (0.5 * res)).ceil() as usize).clamp(1, 100_000);
    for k in 0..=n {
        let p = a + (b - a) * (k as f64 / n as f64);
        if let Some((x, y)) = pixel_of(grid, p) {
            img.put_pixel(x, y, c);
        }
    }
}

/// A filled square of `half` pixels around a point.
fn marker(img: &mut RgbImage, grid: &OccupancyGrid, p: Point2<f64>, half: i64, c: Rgb<u8>) {
    let Some((x, y)) = pixel_of(grid, p) else {
        return;
    };
    for dy in -half..=half {
        for dx in -half..=half {
            let (px, py) = (i64::from(x) + dx, i64::from(y) + dy);
            if px >= 0 && py >= 0 && px < i64::from(img.width()) && py < i64::from(img.height()) {
                img.put_pixel(px as u32, py as u32, c);
            }
        }
    }
}

fn rgb(i: usize) -> Rgb<u8> {
    let (r, g, b) = colour(i);
    Rgb([r, g, b])
}

/// The world with robot `i`'s trajectory (world-frame points) in colour `i`, its start a
/// square and its end a larger one.
pub fn world_with_trajectories(world: &World, trajectories: &[Vec<Point2<f64>>]) -> RgbImage {
    let grid = world.grid();
    let mut img = grid_picture(grid, |v| match v {
        WALL => WALL_RGB,
        FREE => FREE_RGB,
        _ => OUTSIDE_RGB,
    });
    for (i, path) in trajectories.iter().enumerate() {
        for w in path.windows(2) {
            segment(&mut img, grid, w[0], w[1], rgb(i));
        }
        if let (Some(first), Some(last)) = (path.first(), path.last()) {
            marker(&mut img, grid, *first, 2, rgb(i));
            marker(&mut img, grid, *last, 4, rgb(i));
        }
    }
    img
}

/// A map (values -1, 0..=100) in map_saver's greys, with robot `i` at `robots[i]` (map frame)
/// as a square in colour `i`.
pub fn map_with_robots(grid: &OccupancyGrid, robots: &[Option<Point2<f64>>]) -> RgbImage {
    let mut img = grid_picture(grid, |v| {
        if v < 0 {
            OUTSIDE_RGB
        } else {
            let g = 254 - (i32::from(v.min(100)) * 254 / 100) as u8;
            Rgb([g, g, g])
        }
    });
    for (i, p) in robots.iter().enumerate() {
        if let Some(p) = p {
            marker(&mut img, grid, *p, 3, rgb(i));
        }
    }
    img
}

#[cfg(test)]
mod tests {
    use super::*;
    use engine::geometry::Se2;
    use engine::grid::GridGeometry;

    #[test]
    fn trajectories_are_drawn_north_up_in_their_colours() {
        let geo = GridGeometry::new(20, 10, 0.1, Se2::identity()).unwrap();
        let mut g = OccupancyGrid::filled(geo, FREE);
        for c in 0..20 {
            g.set(c, 0, WALL);
        }
        let world = World::from_map(g).unwrap();
        let path = vec![Point2::new(0.25, 0.55), Point2::new(1.75, 0.55)];
        let img = world_with_trajectories(&world, &[path]);
        assert_eq!(img.dimensions(), (20, 10));
        // Row 0 (the wall) is the picture's bottom line.
        assert_eq!(img.get_pixel(10, 9), &WALL_RGB);
        // The path runs along row 5, i.e. picture line 4, in colour 0.
        assert_eq!(img.get_pixel(10, 4), &rgb(0));
        assert_eq!(img.get_pixel(10, 2), &FREE_RGB);
    }

    #[test]
    fn maps_show_greys_and_robots() {
        let geo = GridGeometry::new(10, 10, 0.1, Se2::identity()).unwrap();
        let mut g = OccupancyGrid::filled(geo, -1);
        g.set(1, 1, 0);
        g.set(2, 1, 100);
        let img = map_with_robots(&g, &[None, Some(Point2::new(0.75, 0.75))]);
        assert_eq!(img.get_pixel(1, 8), &Rgb([254, 254, 254]));
        assert_eq!(img.get_pixel(2, 8), &Rgb([0, 0, 0]));
        assert_eq!(img.get_pixel(0, 0), &OUTSIDE_RGB);
        assert_eq!(img.get_pixel(7, 2), &rgb(1));
    }
}
