"""Occupancy maps: the ROS map_server format both ways, cell geometry, inflation, the distance field,
the rendered map of a course, and the map commands' summary and picture."""

import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from matplotlib.path import Path as MplPath
from PIL import Image

from pfd.config import RobotConfig
from pfd.errors import DataFormatError
from pfd.geometry import distances_to_polyline
from pfd.formats.map_tools import map_png, map_summary
from pfd.formats.map_server import load_map, save_map
from pfd.navigation.occupancy_map import OccupancyMap
from pfd.navigation.site_map import render_course
from pfd.sim_drivers.course import course_from_dict, load_course

grids = hnp.arrays(np.int8, hnp.array_shapes(min_dims=2, max_dims=2, min_side=1, max_side=12), elements=st.sampled_from([-1, 0, 100]))
resolutions = st.sampled_from([0.01, 0.025, 0.05, 0.1, 0.25, 1.0])
coordinates = st.floats(-500, 500, allow_nan=False)


def _pgm(pixels: list[list[int]], ascii_: bool = False) -> bytes:
    """A PGM image written by hand, top row first, as a map_saver image is."""
    rows, cols = len(pixels), len(pixels[0])
    if ascii_:
        body = "\n".join(" ".join(str(v) for v in row) for row in pixels)
        return f"P2\n# by hand\n{cols} {rows}\n255\n{body}\n".encode()
    return f"P5\n{cols} {rows}\n255\n".encode() + bytes(v for row in pixels for v in row)


def _yaml(**values: str) -> str:
    """A map_server YAML written by hand; a value of None leaves the key out."""
    keys = {
        "image": "room.pgm",
        "resolution": "0.05",
        "origin": "[0.0, 0.0, 0.0]",
        "negate": "0",
        "occupied_thresh": "0.65",
        "free_thresh": "0.196",
    }
    keys.update(values)
    return "".join(f"{k}: {v}\n" for k, v in keys.items() if v is not None)


# --- Round trips -----------------------------------------------------------------------------


@pytest.mark.parametrize("image", ["pgm", "png"])
@settings(max_examples=25, deadline=None)
@given(grid=grids, resolution=resolutions, x=coordinates, y=coordinates)
def test_save_then_load_is_exact(image, grid, resolution, x, y):
    m = OccupancyMap(grid, resolution, (x, y, 0.0))
    with tempfile.TemporaryDirectory() as tmp:
        back = load_map(save_map(m, Path(tmp) / "map.yaml", image=image))
    np.testing.assert_array_equal(back.grid, m.grid)
    assert back.resolution == m.resolution
    assert back.origin == m.origin


def test_saved_files_are_what_map_saver_writes(tmp_path, monkeypatch):
    grid = np.array([[0, 100, -1], [0, 0, 100]], dtype=np.int8)
    path = save_map(OccupancyMap(grid, 0.05, (-1.0, 2.5, 0.0)), tmp_path / "maps" / "lab.yaml")
    assert path == tmp_path / "maps" / "lab.yaml"
    image = (tmp_path / "maps" / "lab.pgm").read_bytes()
    assert image.startswith(b"P5\n3 2\n255\n")
    assert image[-6:] == bytes([254, 254, 0, 254, 0, 205])  # top row (y max) first: 0 occupied, 254 free, 205 unknown
    text = path.read_text()
    for line in ("image: lab.pgm", "mode: trinary", "resolution: 0.05", "origin: [-1.0, 2.5, 0.0]", "negate: 0", "occupied_thresh: 0.65", "free_thresh: 0.196"):
        assert line in text.splitlines()
    monkeypatch.chdir(tmp_path)  # the image is found next to the YAML, not in the working directory
    np.testing.assert_array_equal(load_map("maps/lab.yaml").grid, grid)


def test_intermediate_costs_are_saved_as_unknown(tmp_path):
    m = OccupancyMap(np.array([[0, 1, 50, 99, 100]]), 0.1, (0.0, 0.0, 0.0))
    assert load_map(save_map(m, tmp_path / "m.yaml", image="png")).grid.tolist() == [[0, -1, -1, -1, 100]]


# --- ROS-style files written by hand -------------------------------------------------------------

# Image rows top first: the top-left pixel is black (occupied for negate 0).
PIXELS = [
    [0, 254, 205, 128],
    [254, 254, 254, 254],
    [254, 10, 250, 100],
]


@pytest.mark.parametrize(
    ("mode", "negate", "expected_bottom_up"),
    [
        # p = (255 - v) / 255: 0 -> 1 occupied, 254 -> 0.004 free, 205 -> 0.19608 unknown, 128 -> 0.498 unknown,
        # 10 -> 0.96 occupied, 250 -> 0.02 free, 100 -> 0.61 unknown.
        ("trinary", "0", [[0, 100, 0, -1], [0, 0, 0, 0], [100, 0, -1, -1]]),
        # p = v / 255: 0 -> free, 254 -> occupied, 205 -> 0.80 occupied, 128 -> 0.50 unknown, 10 -> free, 250 -> occupied, 100 -> 0.39 unknown.
        ("trinary", "1", [[100, 0, 100, -1], [100, 100, 100, 100], [0, 100, 100, -1]]),
        # scale: rint(100 (p - 0.196) / (0.65 - 0.196)): 128 -> 67, 100 -> 91, 205 -> 0.
        ("scale", "0", [[0, 100, 0, 91], [0, 0, 0, 0], [100, 0, 0, 67]]),
        # raw: the pixel value is the cell value, above 100 unknown (negate does not apply).
        ("raw", "1", [[-1, 10, -1, 100], [-1, -1, -1, -1], [0, -1, -1, -1]]),
    ],
)
def test_hand_written_ros_map_loads_to_the_expected_cells(tmp_path, mode, negate, expected_bottom_up):
    (tmp_path / "maps").mkdir()
    (tmp_path / "maps" / "room.pgm").write_bytes(_pgm(PIXELS))
    (tmp_path / "room.yaml").write_text(
        _yaml(image="maps/room.pgm", resolution="0.1", origin="[-1.5, 2.0, 0.0]", negate=negate, mode=mode)
    )
    m = load_map(tmp_path / "room.yaml")
    assert m.grid.tolist() == expected_bottom_up
    assert m.resolution == 0.1 and m.origin == (-1.5, 2.0, 0.0)


def test_the_images_top_left_pixel_is_at_max_y_min_x(tmp_path):
    (tmp_path / "room.pgm").write_bytes(_pgm([[0, 254, 254], [254, 254, 254]]))
    (tmp_path / "room.yaml").write_text(_yaml(resolution="0.5", origin="[10.0, -4.0, 0.0]"))
    m = load_map(tmp_path / "room.yaml")
    assert m.shape == (2, 3)
    assert np.argwhere(m.occupied()).tolist() == [[1, 0]]
    np.testing.assert_allclose(m.cell_to_world([[1, 0]]), [[10.25, -3.25]])  # min x, max y
    assert m.world_to_cell([[10.01, -3.01]]).tolist() == [[1, 0]]


def test_ascii_pgm_reads_like_binary(tmp_path):
    (tmp_path / "room.pgm").write_bytes(_pgm(PIXELS, ascii_=True))
    (tmp_path / "room.yaml").write_text(_yaml())
    assert load_map(tmp_path / "room.yaml").grid.tolist() == [[0, 100, 0, -1], [0, 0, 0, 0], [100, 0, -1, -1]]


@pytest.mark.parametrize(("mode", "expected"), [("trinary", [[100, -1, 0, 0]]), ("scale", [[100, 30, 0, -1]])])
def test_png_colours_are_averaged_and_transparency_is_unknown_in_scale_mode(tmp_path, mode, expected):
    rgba = np.array([[[0, 0, 30, 255], [255, 0, 255, 255], [254, 254, 254, 255], [254, 254, 254, 0]]], dtype=np.uint8)
    Image.fromarray(rgba, mode="RGBA").save(tmp_path / "room.png")
    (tmp_path / "room.yaml").write_text(_yaml(image="room.png", mode=mode))
    # Averages 10 (occupied), 170 (p = 0.333: unknown, or cost rint(30.25) = 30), 254 (free); the last pixel is transparent.
    assert load_map(tmp_path / "room.yaml").grid.tolist() == expected


def test_sixteen_bit_pgm_is_scaled_to_full_range(tmp_path):
    (tmp_path / "room.pgm").write_bytes(b"P5\n3 1\n1000\n" + np.array([0, 996, 600], dtype=">u2").tobytes())
    (tmp_path / "room.yaml").write_text(_yaml())
    assert load_map(tmp_path / "room.yaml").grid.tolist() == [[100, 0, -1]]


# --- Malformed files -------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("yaml_text", "image", "fragment"),
    [
        *((_yaml(**{key: None}), None, f"{key}: missing") for key in ("image", "resolution", "origin", "negate", "occupied_thresh", "free_thresh")),
        (_yaml(resolution="abc"), None, "resolution: expected a finite number, got 'abc'"),
        (_yaml(resolution=".nan"), None, "resolution: expected a finite number"),
        (_yaml(resolution="true"), None, "resolution: expected a finite number"),
        (_yaml(resolution="0"), None, "resolution: must be positive"),
        (_yaml(resolution="-0.05"), None, "resolution: must be positive"),
        (_yaml(origin="[0.0, 0.0]"), None, "origin: expected [x, y, yaw]"),
        (_yaml(origin="[0.0, zero, 0.0]"), None, "origin: expected a finite number"),
        (_yaml(origin="[0.0, 0.0, 0.5]"), None, "origin: rotated maps are not supported: yaw must be 0"),
        (_yaml(negate="2"), None, "negate: expected 0 or 1"),
        (_yaml(occupied_thresh="1.5"), None, "occupied_thresh: must be between 0 and 1"),
        (_yaml(free_thresh="0.7"), None, "free_thresh: must be below occupied_thresh"),
        (_yaml(mode="fancy"), None, "mode: expected one of trinary, scale, raw"),
        (_yaml(image="''"), None, "image: expected an image file name"),
        (_yaml(image="elsewhere.pgm"), None, "elsewhere.pgm: no such file"),
        (_yaml(), b"this is not an image", "room.pgm: cannot decode"),
        (_yaml(), b"P5\n4 3\n255\n\x00\x00\x00", "room.pgm: cannot decode"),
        ("image: [room.pgm\nresolution: 0.05\n", None, "invalid YAML at line"),
        ("- image\n- resolution\n", None, "not a map_server YAML"),
        ("", None, "not a map_server YAML"),
    ],
)
def test_a_malformed_map_gives_one_clear_line(tmp_path, yaml_text, image, fragment):
    (tmp_path / "room.pgm").write_bytes(_pgm(PIXELS) if image is None else image)
    (tmp_path / "room.yaml").write_text(yaml_text)
    with pytest.raises(DataFormatError) as err:
        load_map(tmp_path / "room.yaml")
    message = str(err.value)
    assert "\n" not in message
    assert message.startswith(str(tmp_path / "room.yaml"))
    assert fragment in message


def test_missing_yaml_and_unsupported_image_mode(tmp_path):
    with pytest.raises(DataFormatError, match=r"nowhere\.yaml: no such map file"):
        load_map(tmp_path / "nowhere.yaml")
    Image.fromarray(np.zeros((2, 2), dtype=np.float32), mode="F").save(tmp_path / "room.tif")
    (tmp_path / "room.yaml").write_text(_yaml(image="room.tif"))
    with pytest.raises(DataFormatError, match="unsupported image mode F"):
        load_map(tmp_path / "room.yaml")


@pytest.mark.parametrize(
    ("grid", "resolution", "origin"),
    [
        (np.zeros((2, 2), dtype=int), 0.05, (0.0, 0.0, 0.1)),
        (np.full((2, 2), 101), 0.05, (0.0, 0.0, 0.0)),
        (np.zeros((2, 2), dtype=float), 0.05, (0.0, 0.0, 0.0)),
        (np.zeros(4, dtype=int), 0.05, (0.0, 0.0, 0.0)),
        (np.zeros((2, 2), dtype=int), 0.0, (0.0, 0.0, 0.0)),
        (np.zeros((2, 2), dtype=int), 0.05, (0.0, float("nan"), 0.0)),
    ],
)
def test_an_impossible_map_is_refused(grid, resolution, origin):
    with pytest.raises(ValueError):
        OccupancyMap(grid, resolution, origin)


def test_the_grid_is_a_read_only_copy():
    source = np.zeros((2, 3), dtype=np.int8)
    m = OccupancyMap(source, 0.05, (0, 0, 0))
    source[0, 0] = 100
    assert m.grid[0, 0] == 0
    with pytest.raises(ValueError):
        m.grid[0, 0] = 100


# --- Cell geometry -----------------------------------------------------------------------------


@given(resolution=resolutions, x=coordinates, y=coordinates, rc=hnp.arrays(np.intp, (5, 2), elements=st.integers(-2000, 2000)))
def test_cell_to_world_and_back_are_inverse_at_cell_centres(resolution, x, y, rc):
    m = OccupancyMap(np.zeros((1, 1), dtype=np.int8), resolution, (x, y, 0.0))
    np.testing.assert_array_equal(m.world_to_cell(m.cell_to_world(rc)), rc)


@given(resolution=resolutions, x=coordinates, y=coordinates, xy=hnp.arrays(float, (5, 2), elements=st.floats(-800, 800)))
def test_a_point_lies_in_the_cell_it_maps_to(resolution, x, y, xy):
    m = OccupancyMap(np.zeros((1, 1), dtype=np.int8), resolution, (x, y, 0.0))
    offset = np.abs(m.cell_to_world(m.world_to_cell(xy)) - xy)
    assert np.all(offset <= resolution / 2 * (1 + 1e-6) + 1e-9)


def test_inside_is_the_grid():
    m = OccupancyMap(np.zeros((3, 4), dtype=np.int8), 0.1, (0, 0, 0))
    rc = np.array([[0, 0], [2, 3], [3, 0], [0, 4], [-1, 0], [0, -1]])
    assert m.inside(rc).tolist() == [True, True, False, False, False, False]


# --- Inflation and the distance field against brute force ------------------------------------------


def _brute_distances(m: OccupancyMap, targets: np.ndarray) -> np.ndarray:
    """Metres from every cell centre to the nearest of the (K, 2) target cells' centres (inf with none)."""
    rows, cols = m.shape
    cells = np.argwhere(np.ones((rows, cols), dtype=bool))
    if len(targets) == 0:
        return np.full((rows, cols), np.inf)
    d = np.hypot(*(cells[:, None, :] - targets[None, :, :]).transpose(2, 0, 1)) * m.resolution
    return d.min(axis=1).reshape(rows, cols)


@settings(max_examples=60, deadline=None)
@given(grid=grids, resolution=resolutions, radius_cells=st.floats(0, 6))
def test_inflation_grows_everything_not_free_and_the_maps_edge(grid, resolution, radius_cells):
    m = OccupancyMap(grid, resolution, (0.0, 0.0, 0.0))
    rows, cols = m.shape
    border = [(r, c) for r in range(-1, rows + 1) for c in range(-1, cols + 1) if not (0 <= r < rows and 0 <= c < cols)]
    targets = np.vstack([np.argwhere(grid != 0), np.array(border)])
    d = _brute_distances(m, targets)
    radius = radius_cells * resolution
    assume(np.all((d == 0) | (np.abs(d - radius) > 1e-9 * resolution)))  # no centre exactly at the radius
    np.testing.assert_array_equal(m.inflated(radius), d <= radius)


@settings(max_examples=60, deadline=None)
@given(grid=grids, resolution=resolutions, max_distance=st.floats(0.01, 5))
def test_distance_field_is_the_saturated_distance_to_occupied_cells(grid, resolution, max_distance):
    m = OccupancyMap(grid, resolution, (3.0, -7.0, 0.0))
    expected = np.minimum(_brute_distances(m, np.argwhere(grid == 100)), max_distance)
    field = m.distance_field(max_distance)
    assert field.dtype == np.float32
    np.testing.assert_allclose(field, expected, rtol=1e-6)


def test_bad_radius_and_max_distance_are_refused():
    m = OccupancyMap(np.zeros((2, 2), dtype=np.int8), 0.05, (0, 0, 0))
    with pytest.raises(ValueError):
        m.inflated(-0.1)
    with pytest.raises(ValueError):
        m.distance_field(0.0)


# --- The rendered map of a course --------------------------------------------------------------


def test_render_slalom_marks_its_obstacles_and_walls_and_keeps_the_way_free():
    course = load_course("slalom")
    m = render_course(course, resolution=0.05)
    centres = m.cell_to_world(np.argwhere(np.ones(m.shape, dtype=bool)))
    expected = np.zeros(len(centres), dtype=bool)
    on_an_edge = np.zeros(len(centres), dtype=bool)  # a centre on an outline may fall either way
    for _, polygon, _ in course.footprints():  # every slalom obstacle reaches the laser
        expected |= MplPath(polygon).contains_points(centres)
        on_an_edge |= distances_to_polyline(centres, np.vstack([polygon, polygon[:1]])) < 1e-9
    np.testing.assert_array_equal(m.occupied().ravel()[~on_an_edge], expected[~on_an_edge])
    for obstacle in course.obstacles:
        assert m.grid[tuple(m.world_to_cell(obstacle.polygon.mean(axis=0)))] == 100
    assert not np.any(m.grid == -1)

    path_cells = m.world_to_cell(course.person.path)
    assert np.all(m.free()[path_cells[:, 0], path_cells[:, 1]])
    clearance = m.distance_field(2.0)[path_cells[:, 0], path_cells[:, 1]]
    assert clearance.min() >= RobotConfig().width / 2  # the course keeps its path this clear, and more
    start = m.world_to_cell(course.robot_pose.position)
    assert m.free()[tuple(start)]

    # The hall (walls from (-3, -3) to (18.2, 3), 0.1 m thick) and a 1 m margin fit, on a resolution multiple.
    assert np.all(m.inside(m.world_to_cell([[-4.0, -4.0], [19.19, 3.99]])))
    assert np.allclose(np.array(m.origin[:2]) / 0.05, np.round(np.array(m.origin[:2]) / 0.05))


def test_render_leaves_out_obstacles_below_the_laser():
    course = course_from_dict(
        {
            "name": "low and high",
            "obstacle": [
                {"polygon": [[2.0, 1.0], [2.5, 1.0], [2.5, 1.5], [2.0, 1.5]], "height": 0.1},
                {"polygon": [[2.0, -1.5], [2.5, -1.5], [2.5, -1.0], [2.0, -1.0]], "height": 0.5},
            ],
            "person": {"path": [[0.0, 0.0], [4.0, 0.0]], "speed": 0.5},
            "robot": {"pose": [-1.0, 0.0, 0.0]},
        }
    )
    low, high = (tuple(c) for c in render_course(course).world_to_cell([[2.25, 1.25], [2.25, -1.25]]))
    at_laser = render_course(course, height=0.24)
    assert at_laser.grid[low] == 0 and at_laser.grid[high] == 100
    near_floor = render_course(course, height=0.05)
    assert near_floor.grid[low] == 100 and near_floor.grid[high] == 100


# --- The map commands' functions ---------------------------------------------------------------


def test_map_summary_counts_cells():
    m = OccupancyMap(np.array([[0, 0, 100, -1], [0, 50, 0, 0]]), 0.5, (1.0, 2.0, 0.0))
    assert map_summary(m) == {
        "rows": 2,
        "cols": 4,
        "width_m": 2.0,
        "height_m": 1.0,
        "resolution_m": 0.5,
        "origin": [1.0, 2.0, 0.0],
        "free_fraction": 5 / 8,
        "occupied_fraction": 1 / 8,
        "unknown_fraction": 2 / 8,
    }


def test_map_png_draws_the_map(tmp_path):
    grid = np.zeros((40, 80), dtype=np.int8)
    grid[:, 40:] = 100
    grid[:20, :40] = -1
    out = map_png(OccupancyMap(grid, 0.05, (0.0, 0.0, 0.0)), tmp_path / "pics" / "map.png", title="test")
    with Image.open(out) as im:
        assert im.format == "PNG"
        rgb = np.asarray(im.convert("RGB")).reshape(-1, 3)
    colours = {tuple(int(v) for v in c) for c in np.unique(rgb, axis=0)}
    assert (0, 0, 0) in colours and (255, 255, 255) in colours
    assert any(abs(r - 199) <= 2 and abs(b - 224) <= 2 for r, _, b in colours)  # the unknown blue-gray


@pytest.mark.parametrize(("written", "value"), [("5e-2", 0.05), ("5.0e-2", 0.05), ("1E-1", 0.1), ("'0.05'", 0.05), ("+.05", 0.05)])
def test_numbers_written_with_an_exponent_are_numbers(tmp_path, written, value):
    """PyYAML (YAML 1.1) reads 5e-2 as a string; map_server's yaml-cpp, and YAML 1.2, read 0.05: so does pfd."""
    (tmp_path / "room.pgm").write_bytes(_pgm(PIXELS))
    (tmp_path / "room.yaml").write_text(_yaml(resolution=written, origin="[-1e0, 2.5E+0, 0]"))
    m = load_map(tmp_path / "room.yaml")
    assert m.resolution == value and m.origin[:2] == (-1.0, 2.5)


def test_a_device_or_a_pipe_is_not_read_as_a_map(tmp_path):
    """`pfd map show /dev/zero` read for ever; a pipe named as the YAML or as its image waited for a writer."""
    import os

    with pytest.raises(DataFormatError, match=r"/dev/zero: not a regular file"):
        load_map("/dev/zero")
    os.mkfifo(tmp_path / "pipe.yaml")
    with pytest.raises(DataFormatError, match=r"pipe\.yaml: not a regular file"):
        load_map(tmp_path / "pipe.yaml")
    os.mkfifo(tmp_path / "pipe.pgm")
    (tmp_path / "room.yaml").write_text(_yaml(image="pipe.pgm"))
    with pytest.raises(DataFormatError, match=r"room\.yaml: image: .*pipe\.pgm: not a regular file"):
        load_map(tmp_path / "room.yaml")
