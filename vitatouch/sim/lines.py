"""Inspection lines: VitaSim defect data the way MVTec AD and VisA are built, one product a line.

A :class:`ProductLine` is one product: a material family, its geometry and finish, and the two
defects inspection looks for on it, each within the sizes a surface-imperfection standard would
name for that product (ISO 8785's scratches, dents, cracks and pits; burrs as ISO 13715 gives an
edge's deviation). Normal variation (colour within the family's palette, lighting, camera pose,
where and how hard the sensor presses, the sensor unit) is what :mod:`vitatouch.sim.objects`
already draws for every part. On a line the paper's three tasks are:

- 2 categories (``defect_presence``): Normal / Defective;
- 3 categories (``defect``): Normal and the line's two defect types;
- 5 categories (``defect_site``): Normal and each type at the part's centre or its edge.

``vitatouch sim --line NAME`` writes one line's data; without ``--line`` the mixed-material set of
every catalogue material and defect stays the hard row.
"""

from __future__ import annotations

from dataclasses import dataclass

Range = tuple[float, float]


@dataclass(frozen=True)
class DefectSize:
    """The size range of one defect type on a line (mm): as :class:`~vitatouch.sim.defects.Defect`
    reads them (length or diameter, width or pit radius, depth or a burr's height)."""

    length_mm: Range
    width_mm: Range
    depth_mm: Range


@dataclass(frozen=True)
class ProductLine:
    """One product and what inspection looks for on it.

    Attributes:
        name: the line's id (``machined_aluminium``).
        product: what an operator calls it.
        materials: catalogue material names the parts are made of.
        shapes: part shapes (plate, disc, block).
        size_mm: range of each side of a part.
        curved: share of parts touched on a curved face (the rest are flat).
        curvature_mm: radius range of a curved face.
        defects: the two defect types of the line and their sizes.
    """

    name: str
    product: str
    materials: tuple[str, ...]
    shapes: tuple[str, ...]
    size_mm: Range
    curved: float
    curvature_mm: Range
    defects: dict[str, DefectSize]

    def __post_init__(self) -> None:
        from vitatouch.sim.defects import DEFECT_TYPES
        from vitatouch.sim.materials import CATALOGUE

        known = {m.name for m in CATALOGUE}
        if unknown := [m for m in self.materials if m not in known]:
            raise ValueError(f"ProductLine.materials: {self.name}: not in the catalogue: {unknown}")
        if len(self.defects) != 2 or set(self.defects) - set(DEFECT_TYPES):
            raise ValueError(f"ProductLine.defects: {self.name} needs two of {', '.join(DEFECT_TYPES)}")

    @property
    def defect_types(self) -> tuple[str, ...]:
        return tuple(self.defects)


LINES: dict[str, ProductLine] = {
    line.name: line
    for line in (
        ProductLine(
            name="machined_aluminium",
            product="machined aluminium and steel blocks (milled faces, broken edges)",
            materials=("brushed aluminium", "polished steel"),
            shapes=("block",),
            size_mm=(40.0, 70.0),
            curved=0.0,
            curvature_mm=(30.0, 90.0),
            defects={
                # A tool or handling scratch on the milled face; a burr left on an edge.
                "scratch": DefectSize((5.0, 14.0), (0.12, 0.3), (0.04, 0.12)),
                "burr": DefectSize((3.0, 7.0), (0.25, 0.5), (0.08, 0.2)),
            },
        ),
        ProductLine(
            name="sheet_steel_panel",
            product="painted and bare sheet-metal panels",
            materials=("polished steel", "polished copper", "brass"),
            shapes=("plate",),
            size_mm=(50.0, 80.0),
            curved=0.5,
            curvature_mm=(40.0, 120.0),
            defects={
                # A dent from a dropped tool; a scratch through the finish.
                "dent": DefectSize((2.5, 6.0), (0.0, 0.0), (0.08, 0.3)),
                "scratch": DefectSize((6.0, 16.0), (0.12, 0.3), (0.03, 0.1)),
            },
        ),
        ProductLine(
            name="ceramic_tile",
            product="glazed ceramic tiles and terracotta",
            materials=("glazed tile", "terracotta"),
            shapes=("plate",),
            size_mm=(45.0, 80.0),
            curved=0.0,
            curvature_mm=(30.0, 90.0),
            defects={
                # A fired crack; pinholes in the glaze.
                "crack": DefectSize((4.0, 12.0), (0.06, 0.14), (0.12, 0.35)),
                "pit": DefectSize((1.5, 3.5), (0.12, 0.3), (0.1, 0.25)),
            },
        ),
        ProductLine(
            name="cast_iron_housing",
            product="cast-iron housings and castings",
            materials=("cast iron",),
            shapes=("block", "disc"),
            size_mm=(40.0, 75.0),
            curved=0.4,
            curvature_mm=(20.0, 80.0),
            defects={
                # A shrinkage crack; gas porosity at the skin.
                "crack": DefectSize((5.0, 12.0), (0.07, 0.14), (0.15, 0.35)),
                "pit": DefectSize((2.0, 3.5), (0.15, 0.3), (0.12, 0.25)),
            },
        ),
        ProductLine(
            name="moulded_abs_cover",
            product="injection-moulded ABS and polypropylene covers",
            materials=("glossy ABS", "textured polypropylene", "nylon"),
            shapes=("plate", "disc"),
            size_mm=(35.0, 70.0),
            curved=0.55,
            curvature_mm=(15.0, 70.0),
            defects={
                # Voids and sink pits of the moulding; a scratch from the ejector or handling.
                "pit": DefectSize((1.5, 3.0), (0.12, 0.28), (0.1, 0.22)),
                "scratch": DefectSize((5.0, 14.0), (0.12, 0.28), (0.04, 0.12)),
            },
        ),
        ProductLine(
            name="float_glass_pane",
            product="float-glass panes and covers",
            materials=("float glass", "acrylic sheet"),
            shapes=("plate",),
            size_mm=(50.0, 80.0),
            curved=0.0,
            curvature_mm=(30.0, 90.0),
            defects={
                "scratch": DefectSize((6.0, 16.0), (0.12, 0.25), (0.03, 0.1)),
                "crack": DefectSize((5.0, 12.0), (0.05, 0.12), (0.12, 0.3)),
            },
        ),
    )
}


def get_line(name: str) -> ProductLine:
    """The line of that name.

    Raises:
        ValueError: no such line (the message lists them).
    """
    try:
        return LINES[name]
    except KeyError:
        raise ValueError(f"unknown product line {name!r}; known: {', '.join(LINES)}") from None


def parse_lines(text: str, source: str) -> tuple[str, ...]:
    """Product-line names, comma-separated, in order and once each (``none``: no line), as a
    flag or an environment variable (``source``) gives them. Every name must be a known line.

    Raises:
        VitaTouchError: no name at all, or an unknown one (one line, naming ``source``).
    """
    from vitatouch.errors import VitaTouchError

    if text.strip().lower() == "none":
        return ()
    names = tuple(dict.fromkeys(n.strip() for n in text.split(",") if n.strip()))
    if not names:
        raise VitaTouchError(f"{source} takes product-line names (or none) separated by commas, got {text!r}")
    for name in names:
        try:
            get_line(name)
        except ValueError as exc:
            raise VitaTouchError(f"{source}: {exc}") from None
    return names
