"""The VitaSim materials catalogue: real materials with the paper's annotation schema.

Each material carries its hardness (Hard/Soft), roughness (Smooth/Textured/Rough), five material
descriptors from a controlled vocabulary (as VitaSet's template-constrained annotations have), and
the physical and optical parameters the simulator draws an object's instance from: colour palette,
gloss, surface texture, roughness spectrum and stiffness relative to the gel. Palettes deliberately
overlap across classes (black rubber, black ABS, black cast iron), so colour alone does not tell.
"""

from __future__ import annotations

from dataclasses import dataclass

HARDNESS = ("Hard", "Soft")
ROUGHNESS = ("Smooth", "Textured", "Rough")

#: The controlled vocabulary of material descriptors. Predictions outside it are dropped when
#: descriptor recall is scored.
VOCABULARY = (
    "abrasive", "brittle", "brushed", "bumpy", "ceramic", "cold", "coarse", "dense", "dimpled",
    "elastic", "fibrous", "fine", "flexible", "fluffy", "fuzzy", "glossy", "grainy", "grippy",
    "gritty", "hard", "knurled", "leathery", "lightweight", "matte", "metallic", "papery",
    "patterned", "polished", "porous", "reflective", "ribbed", "ridged", "rigid", "rough",
    "rubbery", "sandy", "slippery", "smooth", "soft", "spongy", "squishy", "stony", "textured",
    "translucent", "transparent", "warm", "waxy", "woody", "woven",
)

#: Surface textures the surface generator knows (see ``vitatouch.sim.surfaces``).
TEXTURES = ("none", "brushed", "knurl", "diamond_plate", "layers", "pebbled", "dimpled", "ribbed",
            "grain", "weave", "porous", "grit", "beads", "leather", "fibres", "cells")

Colour = tuple[int, int, int]

_GREYS: tuple[Colour, ...] = ((40, 40, 42), (90, 90, 95), (150, 150, 155), (200, 200, 205))
_VIVID: tuple[Colour, ...] = ((200, 40, 40), (40, 90, 200), (40, 150, 60), (230, 200, 40),
                              (240, 130, 30), (120, 60, 160), (235, 235, 235), (30, 30, 30))


@dataclass(frozen=True)
class Material:
    """One catalogue material; an object is an instance drawn from these ranges.

    Attributes:
        name: e.g. "brushed aluminium".
        category: metal, plastic, rubber, foam, wood, fabric, ceramic, glass, paper, abrasive,
            stone, composite, leather.
        hardness: one of :data:`HARDNESS`.
        roughness: one of :data:`ROUGHNESS`.
        descriptors: five words of :data:`VOCABULARY`.
        colours: base colours (sRGB) an instance is drawn around.
        gloss: specular strength in the camera view, 0..1.
        metallic: highlights take the base colour (metals) rather than white.
        transparency: how much of the bench shows through (glass, acrylic), 0..1.
        texture: one of :data:`TEXTURES`.
        texture_pitch_mm: range of the texture's period or feature size.
        texture_depth_mm: range of its relief.
        rms_mm: range of the random roughness's RMS height.
        corr_mm: range of its correlation length.
        stiffness: range (log-uniform) of object / gel stiffness (contact.press).
    """

    name: str
    category: str
    hardness: str
    roughness: str
    descriptors: tuple[str, str, str, str, str]
    colours: tuple[Colour, ...]
    gloss: float
    metallic: bool
    transparency: float
    texture: str
    texture_pitch_mm: tuple[float, float]
    texture_depth_mm: tuple[float, float]
    rms_mm: tuple[float, float]
    corr_mm: tuple[float, float]
    stiffness: tuple[float, float]

    def __post_init__(self) -> None:
        if self.hardness not in HARDNESS:
            raise ValueError(f"{self.name}: hardness must be one of {HARDNESS}")
        if self.roughness not in ROUGHNESS:
            raise ValueError(f"{self.name}: roughness must be one of {ROUGHNESS}")
        if len(self.descriptors) != 5 or len(set(self.descriptors)) != 5:
            raise ValueError(f"{self.name}: needs five distinct descriptors")
        bad = [d for d in self.descriptors if d not in VOCABULARY]
        if bad:
            raise ValueError(f"{self.name}: descriptors outside the vocabulary: {bad}")
        if self.texture not in TEXTURES:
            raise ValueError(f"{self.name}: unknown texture {self.texture!r}")
        if not self.colours:
            raise ValueError(f"{self.name}: needs at least one colour")


def _m(name, category, hardness, roughness, descriptors, colours, gloss, texture, pitch, depth,
       rms, corr, stiffness, *, metallic=False, transparency=0.0) -> Material:
    return Material(name, category, hardness, roughness, tuple(descriptors.split(", ")),
                    tuple(colours), gloss, metallic, transparency, texture, pitch, depth, rms,
                    corr, stiffness)


_HARD = (3e3, 3e4)   # metals, glass, ceramics, stone
_FIRM = (40, 400)    # plastics, woods, composites
_SOFT = (0.6, 3.0)   # rubbers, leather, dense fabric
_SQUISHY = (0.08, 0.6)  # foams, fleece, felt

CATALOGUE: tuple[Material, ...] = (
    # metals
    _m("polished steel", "metal", "Hard", "Smooth", "metallic, polished, reflective, cold, hard",
       _GREYS[1:], 0.95, "none", (1, 1), (0, 0), (0.0005, 0.002), (0.2, 0.6), _HARD, metallic=True),
    _m("brushed aluminium", "metal", "Hard", "Smooth", "metallic, brushed, matte, cold, rigid",
       ((170, 172, 178), (140, 142, 150), (200, 200, 205)), 0.55, "brushed", (0.05, 0.15),
       (0.003, 0.01), (0.001, 0.003), (0.1, 0.3), _HARD, metallic=True),
    _m("knurled steel", "metal", "Hard", "Textured", "metallic, knurled, patterned, grippy, hard",
       _GREYS[1:3], 0.6, "knurl", (0.6, 1.4), (0.08, 0.2), (0.001, 0.004), (0.1, 0.3), _HARD,
       metallic=True),
    _m("cast iron", "metal", "Hard", "Rough", "metallic, rough, grainy, coarse, dense",
       ((60, 58, 56), (85, 80, 78), (45, 45, 48)), 0.2, "grit", (0.15, 0.4), (0.03, 0.08),
       (0.02, 0.05), (0.1, 0.3), _HARD, metallic=True),
    _m("polished copper", "metal", "Hard", "Smooth", "metallic, glossy, reflective, cold, dense",
       ((184, 115, 51), (160, 95, 45), (200, 130, 80)), 0.9, "none", (1, 1), (0, 0),
       (0.0005, 0.002), (0.2, 0.6), _HARD, metallic=True),
    _m("brass", "metal", "Hard", "Smooth", "metallic, polished, reflective, hard, dense",
       ((200, 170, 80), (180, 150, 60), (215, 190, 110)), 0.85, "none", (1, 1), (0, 0),
       (0.0008, 0.003), (0.2, 0.6), _HARD, metallic=True),
    _m("diamond plate steel", "metal", "Hard", "Textured",
       "metallic, patterned, ridged, grippy, rigid", _GREYS[1:], 0.5, "diamond_plate", (3, 6),
       (0.2, 0.5), (0.002, 0.006), (0.1, 0.3), _HARD, metallic=True),
    # plastics
    _m("glossy ABS", "plastic", "Hard", "Smooth", "glossy, smooth, rigid, lightweight, hard",
       _VIVID, 0.7, "none", (1, 1), (0, 0), (0.0008, 0.003), (0.2, 0.6), _FIRM),
    _m("3D-printed PLA", "plastic", "Hard", "Textured", "ridged, patterned, matte, rigid, lightweight",
       _VIVID, 0.3, "layers", (0.15, 0.35), (0.02, 0.06), (0.002, 0.006), (0.1, 0.3), _FIRM),
    _m("textured polypropylene", "plastic", "Hard", "Textured",
       "bumpy, matte, waxy, rigid, lightweight", _VIVID + _GREYS, 0.25, "pebbled", (0.4, 1.0),
       (0.03, 0.08), (0.002, 0.006), (0.1, 0.3), _FIRM),
    _m("acrylic sheet", "plastic", "Hard", "Smooth", "transparent, glossy, smooth, rigid, slippery",
       ((220, 225, 230), (200, 215, 230)), 0.9, "none", (1, 1), (0, 0), (0.0005, 0.002),
       (0.2, 0.6), _FIRM, transparency=0.7),
    _m("nylon", "plastic", "Hard", "Smooth", "matte, smooth, waxy, rigid, dense",
       ((235, 232, 220), (30, 30, 30), (200, 195, 180)), 0.3, "none", (1, 1), (0, 0),
       (0.002, 0.005), (0.1, 0.4), _FIRM),
    _m("HDPE board", "plastic", "Hard", "Textured", "waxy, matte, grainy, rigid, dense",
       ((240, 240, 238), (230, 230, 215), (60, 130, 70)), 0.2, "dimpled", (0.8, 2.0),
       (0.02, 0.06), (0.004, 0.01), (0.1, 0.3), _FIRM),
    # rubbers and elastomers
    _m("silicone sheet", "rubber", "Soft", "Smooth", "rubbery, elastic, soft, smooth, grippy",
       (*_VIVID, (200, 60, 60)), 0.35, "none", (1, 1), (0, 0), (0.001, 0.004), (0.2, 0.6), _SOFT),
    _m("natural rubber", "rubber", "Soft", "Smooth", "rubbery, elastic, flexible, matte, grippy",
       ((40, 38, 36), (150, 110, 60), (90, 90, 90)), 0.2, "none", (1, 1), (0, 0),
       (0.002, 0.006), (0.1, 0.4), _SOFT),
    _m("ribbed rubber mat", "rubber", "Soft", "Textured", "ribbed, rubbery, grippy, flexible, patterned",
       ((35, 35, 35), (70, 70, 72), (40, 60, 120)), 0.15, "ribbed", (1.5, 3.5), (0.25, 0.6),
       (0.002, 0.006), (0.1, 0.4), _SOFT),
    _m("neoprene", "rubber", "Soft", "Textured", "spongy, flexible, soft, matte, fine",
       ((30, 30, 32), (40, 60, 120), (60, 60, 60)), 0.1, "cells", (0.2, 0.5), (0.02, 0.05),
       (0.003, 0.008), (0.05, 0.2), _SOFT),
    # foams
    _m("polyurethane foam", "foam", "Soft", "Rough", "porous, spongy, squishy, soft, lightweight",
       ((230, 200, 80), (200, 200, 190), (60, 60, 65), (80, 120, 190)), 0.0, "porous",
       (0.4, 1.0), (0.15, 0.4), (0.01, 0.03), (0.1, 0.3), _SQUISHY),
    _m("memory foam", "foam", "Soft", "Textured", "squishy, soft, porous, fine, warm",
       ((235, 235, 225), (200, 200, 200), (120, 160, 200)), 0.0, "porous", (0.15, 0.35),
       (0.04, 0.1), (0.005, 0.012), (0.05, 0.2), _SQUISHY),
    _m("EVA foam", "foam", "Soft", "Smooth", "smooth, squishy, lightweight, matte, flexible",
       _VIVID, 0.1, "none", (1, 1), (0, 0), (0.002, 0.006), (0.1, 0.4), _SQUISHY),
    _m("expanded polystyrene", "foam", "Soft", "Textured", "bumpy, lightweight, brittle, matte, porous",
       ((245, 245, 245), (235, 235, 230)), 0.05, "beads", (2.0, 4.0), (0.05, 0.15),
       (0.004, 0.01), (0.05, 0.2), (1.0, 4.0)),
    # woods
    _m("sanded oak", "wood", "Hard", "Textured", "woody, grainy, matte, warm, hard",
       ((170, 130, 85), (150, 110, 70), (190, 150, 100)), 0.15, "grain", (0.6, 1.6),
       (0.02, 0.06), (0.004, 0.01), (0.1, 0.3), _FIRM),
    _m("rough-sawn pine", "wood", "Hard", "Rough", "woody, rough, coarse, fibrous, warm",
       ((210, 175, 120), (190, 155, 105), (220, 190, 140)), 0.05, "fibres", (0.3, 0.8),
       (0.06, 0.15), (0.02, 0.05), (0.1, 0.3), _FIRM),
    _m("varnished walnut", "wood", "Hard", "Smooth", "glossy, woody, polished, warm, smooth",
       ((95, 60, 40), (80, 50, 35), (115, 75, 50)), 0.75, "grain", (0.8, 2.0), (0.0, 0.004),
       (0.0008, 0.003), (0.2, 0.6), _FIRM),
    _m("cork", "wood", "Soft", "Rough", "porous, lightweight, spongy, grainy, warm",
       ((180, 140, 95), (160, 120, 80), (195, 155, 110)), 0.0, "cells", (0.3, 0.8),
       (0.05, 0.15), (0.015, 0.04), (0.05, 0.2), (0.8, 3.0)),
    _m("MDF", "wood", "Hard", "Smooth", "matte, fine, dense, rigid, warm",
       ((175, 140, 100), (160, 125, 90)), 0.1, "none", (1, 1), (0, 0), (0.003, 0.008),
       (0.05, 0.2), _FIRM),
    # fabrics and leather
    _m("denim", "fabric", "Soft", "Textured", "woven, fibrous, coarse, flexible, matte",
       ((50, 70, 120), (70, 95, 150), (35, 45, 80)), 0.0, "weave", (0.4, 0.8), (0.06, 0.15),
       (0.004, 0.01), (0.05, 0.15), _SOFT),
    _m("wool felt", "fabric", "Soft", "Rough", "fuzzy, fibrous, soft, matte, warm",
       _VIVID + _GREYS, 0.0, "fibres", (0.1, 0.3), (0.05, 0.12), (0.02, 0.05), (0.05, 0.15),
       _SQUISHY),
    _m("fleece", "fabric", "Soft", "Smooth", "fluffy, fuzzy, soft, warm, flexible",
       _VIVID + _GREYS, 0.0, "fibres", (0.08, 0.2), (0.01, 0.03), (0.003, 0.008), (0.05, 0.15),
       _SQUISHY),
    _m("cotton canvas", "fabric", "Soft", "Textured", "woven, coarse, matte, flexible, fibrous",
       ((215, 205, 180), (120, 110, 90), (60, 90, 60)), 0.0, "weave", (0.6, 1.2), (0.08, 0.2),
       (0.004, 0.01), (0.05, 0.15), _SOFT),
    _m("leather", "leather", "Soft", "Textured", "leathery, grainy, flexible, warm, soft",
       ((100, 60, 35), (40, 30, 25), (150, 100, 60)), 0.35, "leather", (0.3, 0.8),
       (0.02, 0.05), (0.002, 0.006), (0.05, 0.2), _SOFT),
    _m("satin", "fabric", "Soft", "Smooth", "smooth, glossy, slippery, flexible, fine",
       _VIVID, 0.6, "weave", (0.1, 0.2), (0.002, 0.006), (0.0008, 0.003), (0.05, 0.15), _SOFT),
    _m("burlap", "fabric", "Soft", "Rough", "woven, coarse, fibrous, rough, grippy",
       ((160, 130, 85), (140, 115, 75)), 0.0, "weave", (1.2, 2.2), (0.15, 0.35),
       (0.02, 0.05), (0.05, 0.15), _SOFT),
    # ceramics, glass, stone
    _m("glazed tile", "ceramic", "Hard", "Smooth", "glossy, ceramic, cold, hard, brittle",
       (*_VIVID, (235, 235, 235)), 0.85, "none", (1, 1), (0, 0), (0.0005, 0.002), (0.2, 0.6),
       _HARD),
    _m("terracotta", "ceramic", "Hard", "Rough", "matte, porous, gritty, ceramic, brittle",
       ((190, 95, 60), (170, 85, 55), (200, 120, 80)), 0.05, "grit", (0.1, 0.3), (0.02, 0.05),
       (0.015, 0.035), (0.1, 0.3), _HARD),
    _m("float glass", "glass", "Hard", "Smooth", "transparent, glossy, cold, slippery, brittle",
       ((225, 235, 235), (210, 230, 225)), 1.0, "none", (1, 1), (0, 0), (0.0003, 0.001),
       (0.2, 0.6), _HARD, transparency=0.85),
    _m("frosted glass", "glass", "Hard", "Smooth", "translucent, matte, fine, cold, brittle",
       ((225, 230, 232), (215, 225, 225)), 0.2, "grit", (0.05, 0.1), (0.002, 0.006),
       (0.002, 0.005), (0.02, 0.06), _HARD, transparency=0.4),
    _m("polished granite", "stone", "Hard", "Smooth", "stony, polished, glossy, cold, dense",
       ((60, 58, 60), (150, 140, 135), (110, 90, 85)), 0.8, "none", (1, 1), (0, 0),
       (0.0008, 0.003), (0.2, 0.6), _HARD),
    _m("concrete", "stone", "Hard", "Rough", "stony, gritty, porous, coarse, cold",
       ((150, 150, 145), (120, 120, 118), (175, 172, 165)), 0.0, "grit", (0.3, 0.8),
       (0.05, 0.15), (0.03, 0.07), (0.1, 0.4), _HARD),
    # paper and abrasives
    _m("paper stack", "paper", "Soft", "Smooth", "papery, matte, smooth, lightweight, flexible",
       ((245, 245, 240), (240, 235, 210), (200, 220, 240)), 0.05, "fibres", (0.05, 0.15),
       (0.002, 0.006), (0.002, 0.005), (0.03, 0.1), (2.0, 8.0)),
    _m("corrugated cardboard", "paper", "Soft", "Textured",
       "ridged, papery, lightweight, matte, fibrous", ((180, 145, 100), (165, 130, 90)), 0.0,
       "ribbed", (3.0, 5.0), (0.1, 0.25), (0.004, 0.01), (0.05, 0.2), (1.5, 6.0)),
    _m("coarse sandpaper", "abrasive", "Hard", "Rough", "abrasive, gritty, coarse, sandy, rough",
       ((150, 110, 70), (60, 55, 50), (170, 60, 40)), 0.05, "grit", (0.2, 0.45), (0.08, 0.2),
       (0.02, 0.05), (0.08, 0.2), _FIRM),
    _m("fine sandpaper", "abrasive", "Hard", "Rough", "abrasive, gritty, fine, sandy, matte",
       ((170, 130, 90), (50, 50, 50), (190, 190, 185)), 0.05, "grit", (0.06, 0.15), (0.02, 0.05),
       (0.008, 0.02), (0.03, 0.08), _FIRM),
    # composites
    _m("carbon fibre", "composite", "Hard", "Smooth", "woven, glossy, patterned, rigid, lightweight",
       ((30, 30, 32), (45, 45, 50)), 0.8, "weave", (1.5, 3.0), (0.0, 0.004), (0.0008, 0.003),
       (0.2, 0.6), _FIRM),
    _m("rubber-coated grip", "rubber", "Soft", "Textured", "rubbery, grippy, dimpled, soft, matte",
       ((30, 30, 30), (200, 60, 40), (40, 90, 180)), 0.15, "dimpled", (0.8, 1.6), (0.08, 0.2),
       (0.002, 0.006), (0.1, 0.3), _SOFT),
)

MATERIALS: dict[str, Material] = {m.name: m for m in CATALOGUE}
