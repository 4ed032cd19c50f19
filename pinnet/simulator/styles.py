"""World styles: the knobs that make a town, a campus or an industrial yard.

Every number is a range sampled per object from the world seed; none was tuned on an
evaluation world (there is none yet): they follow typical street dimensions.
"""

from __future__ import annotations

from dataclasses import dataclass

STYLES = ("town", "campus", "industrial")


@dataclass(frozen=True)
class StyleParams:
    name: str
    # street graph
    layout: str                            # "grid" or "organic"
    grid_cols: int = 5
    grid_rows: int = 5
    spacing: tuple[float, float] = (50.0, 95.0)
    jitter: float = 6.0
    bend: float = 0.12
    curved_fraction: float = 0.35
    prune: float = 0.15
    spurs: int = 3
    spur_length: tuple[float, float] = (35.0, 70.0)
    organic_extent: float = 380.0
    organic_spacing: float = 70.0
    half_width: float = 5.0                # centreline to curb
    sidewalk: float = 3.0
    # terrain
    hill_amplitude: float = 1.5
    bump_amplitude: float = 0.03
    curb_height: float = 0.12
    # buildings
    building_prob: float = 0.9             # per edge side
    building_frontage: tuple[float, float] = (10.0, 30.0)
    building_depth: tuple[float, float] = (10.0, 25.0)
    building_height: tuple[float, float] = (4.0, 25.0)
    building_gap: tuple[float, float] = (1.0, 10.0)
    building_setback: tuple[float, float] = (0.0, 4.0)
    # vegetation and street furniture
    street_tree_prob: float = 0.5
    tree_spacing: tuple[float, float] = (8.0, 14.0)
    scattered_trees: int = 60
    pole_spacing: tuple[float, float] = (20.0, 35.0)
    wall_prob: float = 0.25
    fence_prob: float = 0.2
    hedge_prob: float = 0.05
    containers: int = 0
    tanks: int = 0
    benches: int = 0
    # traffic
    parking_prob: float = 0.6
    parking_occupancy: float = 0.6
    vehicles_per_edge: float = 0.35
    pedestrians_per_edge: float = 0.5
    robot_speed: tuple[float, float] = (6.0, 9.0)  # m/s cruise


TOWN = StyleParams(name="town", layout="grid")

CAMPUS = StyleParams(
    name="campus", layout="organic", organic_extent=360.0, organic_spacing=65.0, bend=0.25,
    prune=0.25, spurs=3, half_width=3.0, sidewalk=1.5, hill_amplitude=3.0, bump_amplitude=0.04,
    curb_height=0.05, building_prob=0.3, building_frontage=(15.0, 40.0), building_depth=(12.0, 30.0),
    building_height=(5.0, 18.0), building_gap=(10.0, 40.0), building_setback=(5.0, 18.0),
    street_tree_prob=0.8, tree_spacing=(6.0, 12.0), scattered_trees=400, pole_spacing=(18.0, 30.0),
    wall_prob=0.05, fence_prob=0.05, hedge_prob=0.35, benches=60, parking_prob=0.1,
    vehicles_per_edge=0.05, pedestrians_per_edge=1.5, robot_speed=(3.0, 5.0))

INDUSTRIAL = StyleParams(
    name="industrial", layout="grid", grid_cols=4, grid_rows=4, spacing=(100.0, 150.0), jitter=4.0,
    bend=0.05, curved_fraction=0.15, prune=0.1, spurs=2, half_width=6.0, sidewalk=2.0,
    hill_amplitude=0.5, curb_height=0.0, building_prob=0.7, building_frontage=(30.0, 70.0),
    building_depth=(20.0, 50.0), building_height=(8.0, 16.0), building_gap=(8.0, 25.0),
    building_setback=(2.0, 12.0), street_tree_prob=0.1, scattered_trees=20, pole_spacing=(25.0, 40.0),
    wall_prob=0.15, fence_prob=0.5, containers=220, tanks=14, parking_prob=0.3,
    vehicles_per_edge=0.25, pedestrians_per_edge=0.1, robot_speed=(4.0, 7.0))

_BY_NAME = {s.name: s for s in (TOWN, CAMPUS, INDUSTRIAL)}


def style_params(name: str) -> StyleParams:
    try:
        return _BY_NAME[name]
    except KeyError:
        raise ValueError(f"unknown world style {name!r}; choose one of {', '.join(STYLES)}") from None
