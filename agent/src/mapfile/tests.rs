use super::*;
use engine::grid::{FREE, OCCUPIED};
use std::fs;

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../fixtures/maps")
        .join(name)
}

fn trinary_grid(w: u32, h: u32, origin: [f64; 3]) -> OccupancyGrid {
    let g = GridGeometry::new(w, h, 0.05, se2(origin[0], origin[1], origin[2])).unwrap();
    let cells = (0..w * h)
        .map(|i| match (i * 7 + i / w) % 5 {
            0 => OCCUPIED,
            1 | 2 => FREE,
            _ => UNKNOWN,
        })
        .collect();
    OccupancyGrid::new(g, cells).unwrap()
}

fn err_text(r: Result<LoadedMap, MapFileError>) -> String {
    format!("{}", r.expect_err("should fail"))
}

#[test]
fn loads_real_png_fixture_with_origin() {
    let m = load_map(
        &fixture("freiburg_079_corrected.yaml"),
        &LoadOptions::default(),
    )
    .unwrap();
    assert_eq!((m.grid.width(), m.grid.height()), (875, 402));
    let (x, y, yaw) = engine::geometry::xytheta(&m.grid.geometry().map_from_grid());
    assert_eq!((x, y, yaw), (-26.392004, -10.123681, 0.0));
    let c = m.grid.census();
    assert!(
        c.occupied > 5_000 && c.free > 50_000 && c.unknown > 50_000,
        "{c:?}"
    );
    assert_eq!(c.unknown + c.free + c.occupied, 875 * 402);
}

#[test]
fn loads_real_pgm_fixture_and_flips_rows() {
    let m = load_map(&fixture("hbrs_c069.yaml"), &LoadOptions::default()).unwrap();
    assert_eq!((m.grid.width(), m.grid.height()), (576, 544));
    // The PGM's first pixel row is the grid's last row.
    let bytes = fs::read(fixture("hbrs_c069.pgm")).unwrap();
    let img = image::load_from_memory(&bytes).unwrap().to_luma8();
    let i = Interpretation::default();
    for c in (0..576).step_by(17) {
        assert_eq!(
            m.grid.get(c, 543),
            Some(i.cell(img.get_pixel(c, 0)[0], 255))
        );
        assert_eq!(
            m.grid.get(c, 0),
            Some(i.cell(img.get_pixel(c, 543)[0], 255))
        );
    }
}

#[test]
fn trinary_round_trip_is_exact_pgm_and_png() {
    let dir = tempfile::tempdir().unwrap();
    let grid = trinary_grid(37, 23, [-3.25, 11.5, 0.3]);
    for name in ["m.pgm", "m.png", "sub.yaml"] {
        let saved = save_map(&grid, &dir.path().join(name), &SaveOptions::default()).unwrap();
        let back = load_map(&saved.yaml, &LoadOptions::default()).unwrap();
        assert_eq!(back.grid, grid, "{name}");
    }
}

#[test]
fn saved_pgm_matches_map_saver_levels() {
    let dir = tempfile::tempdir().unwrap();
    let g = GridGeometry::new(3, 1, 0.05, se2(0.0, 0.0, 0.0)).unwrap();
    let grid = OccupancyGrid::new(g, vec![OCCUPIED, FREE, UNKNOWN]).unwrap();
    let saved = save_map(&grid, &dir.path().join("m.pgm"), &SaveOptions::default()).unwrap();
    let bytes = fs::read(&saved.image).unwrap();
    assert!(bytes.starts_with(b"P5"));
    assert_eq!(&bytes[bytes.len() - 3..], &[0, 254, 205]);
    let text = fs::read_to_string(&saved.yaml).unwrap();
    assert!(text.contains("image: m.pgm\n"), "{text}");
    assert!(
        text.contains("occupied_thresh: 0.65\nfree_thresh: 0.196"),
        "{text}"
    );
}

#[test]
fn scale_round_trip_keeps_values_and_unknown_in_png() {
    let dir = tempfile::tempdir().unwrap();
    let g = GridGeometry::new(102, 2, 0.1, se2(1.0, 2.0, 0.0)).unwrap();
    // Every value map_server's scale mode can produce, plus unknown.
    let i = Interpretation {
        mode: MapMode::Scale,
        ..Interpretation::default()
    };
    let mut values: Vec<i8> = (0..=255u8).map(|g| i.cell(g, 255)).collect();
    values.sort_unstable();
    values.dedup();
    let mut cells: Vec<i8> = values.iter().copied().cycle().take(204).collect();
    cells[5] = UNKNOWN;
    cells[150] = UNKNOWN;
    let grid = OccupancyGrid::new(g, cells).unwrap();
    let opts = SaveOptions {
        mode: MapMode::Scale,
    };
    let saved = save_map(&grid, &dir.path().join("s.png"), &opts).unwrap();
    let text = fs::read_to_string(&saved.yaml).unwrap();
    assert!(text.contains("mode: scale"), "{text}");
    let back = load_map(&saved.yaml, &LoadOptions::default()).unwrap();
    assert_eq!(back.grid, grid);

    // In a PGM (no alpha), unknown becomes nav2's 205, which scale mode reads as near-free.
    let saved = save_map(&grid, &dir.path().join("s.pgm"), &opts).unwrap();
    let back = load_map(&saved.yaml, &LoadOptions::default()).unwrap();
    for (a, b) in grid.cells().iter().zip(back.grid.cells()) {
        if *a != UNKNOWN {
            assert_eq!(a, b);
        } else {
            assert!((0..=5).contains(b), "{b}");
        }
    }
}

#[test]
fn yaml_with_relative_image_negate_and_yaw() {
    let dir = tempfile::tempdir().unwrap();
    fs::create_dir(dir.path().join("img")).unwrap();
    // 2x2 image, negated: white (255) is occupied, black (0) free, 128 unknown.
    fs::write(
        dir.path().join("img/n.pgm"),
        b"P5\n# a comment\n2 2\n255\n\xff\x00\x80\x00",
    )
    .unwrap();
    fs::write(
        dir.path().join("map.yaml"),
        "image: img/n.pgm\nresolution: 0.5\norigin: [1.0, 2.0, 1.5707963267948966]\nnegate: 1\noccupied_thresh: 0.65\nfree_thresh: 0.196\n",
    )
    .unwrap();
    let m = load_map(&dir.path().join("map.yaml"), &LoadOptions::default()).unwrap();
    // Top image row (255, 0) is grid row 1.
    assert_eq!(m.grid.cells(), &[UNKNOWN, FREE, OCCUPIED, FREE]);
    assert_eq!(m.image_path, dir.path().join("img/n.pgm"));
    // Yaw honoured: cell (0, 0) centre = (1, 2) + R(90°)(0.25, 0.25) = (0.75, 2.25).
    let p = m.grid.geometry().cell_centre_m(0, 0);
    assert!(
        (p.x - 0.75).abs() < 1e-9 && (p.y - 2.25).abs() < 1e-9,
        "{p}"
    );
}

#[test]
fn reads_ascii_pgm_and_bare_images() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("a.pgm");
    fs::write(&p, b"P2\n3 1\n255\n0 254 205\n").unwrap();
    assert!(err_text(load_map(&p, &LoadOptions::default())).contains("needs a resolution"));
    let opts = LoadOptions {
        bare: Some(BarePlacement {
            resolution: 0.1,
            origin: [0.0, 0.0, 0.0],
        }),
        ..LoadOptions::default()
    };
    let m = load_map(&p, &opts).unwrap();
    assert_eq!(m.grid.cells(), &[OCCUPIED, FREE, UNKNOWN]);
}

#[test]
fn corrupt_inputs_name_the_file_and_the_problem() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let yaml = |name: &str, image: &str| {
        let p = d.join(name);
        fs::write(
            &p,
            format!("image: {image}\nresolution: 0.05\norigin: [0, 0, 0]\n"),
        )
        .unwrap();
        p
    };
    let opts = LoadOptions::default();

    // Missing image: the image path is named.
    let e = err_text(load_map(&yaml("missing.yaml", "nothere.pgm"), &opts));
    assert!(e.contains("nothere.pgm"), "{e}");

    // Truncated PGM: header promises 4x4, body has 3 bytes.
    fs::write(d.join("trunc.pgm"), b"P5\n4 4\n255\n\x00\x00\x00").unwrap();
    let e = err_text(load_map(&yaml("trunc.yaml", "trunc.pgm"), &opts));
    assert!(e.contains("trunc.pgm") && e.contains("bad image"), "{e}");

    // Truncated real PNG.
    let png = fs::read(fixture("freiburg_079_corrected.png")).unwrap();
    fs::write(d.join("cut.png"), &png[..png.len() / 2]).unwrap();
    let e = err_text(load_map(&yaml("cut.yaml", "cut.png"), &opts));
    assert!(e.contains("cut.png") && e.contains("bad image"), "{e}");

    // Garbage.
    fs::write(d.join("junk.pgm"), b"this is not an image at all").unwrap();
    let e = err_text(load_map(&yaml("junk.yaml", "junk.pgm"), &opts));
    assert!(e.contains("junk.pgm") && e.contains("bad image"), "{e}");

    // Absurd dimensions: refused from the header alone, before any allocation.
    fs::write(d.join("huge.pgm"), b"P5\n30000 30000\n255\n\x00").unwrap();
    let e = err_text(load_map(&yaml("huge.yaml", "huge.pgm"), &opts));
    assert!(e.contains("huge.pgm") && e.contains("30000x30000"), "{e}");
    // And the limit is configurable.
    fs::write(d.join("mid.pgm"), b"P5\n300 2\n255\n").unwrap();
    let small = LoadOptions {
        max_side_cells: 100,
        ..opts
    };
    let e = err_text(load_map(&yaml("mid.yaml", "mid.pgm"), &small));
    assert!(e.contains("limit of 100x100"), "{e}");

    // Bad YAML: the YAML is named.
    let p = d.join("bad.yaml");
    fs::write(&p, "image: x.pgm\nresolution: zero\n").unwrap();
    let e = err_text(load_map(&p, &opts));
    assert!(
        e.contains("bad.yaml") && e.contains("not a map_server YAML"),
        "{e}"
    );

    // Unknown extension and missing YAML.
    assert!(err_text(load_map(&d.join("m.txt"), &opts)).contains("unsupported"));
    let e = err_text(load_map(&d.join("none.yaml"), &opts));
    assert!(e.contains("none.yaml"), "{e}");
}

#[test]
fn real_fixture_round_trips_through_pgm() {
    let dir = tempfile::tempdir().unwrap();
    let m = load_map(&fixture("hbrs_c069.yaml"), &LoadOptions::default()).unwrap();
    let saved = save_map(
        &m.grid,
        &dir.path().join("c069.pgm"),
        &SaveOptions::default(),
    )
    .unwrap();
    let back = load_map(&saved.yaml, &LoadOptions::default()).unwrap();
    assert_eq!(back.grid, m.grid);
}
