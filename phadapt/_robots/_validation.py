"""Reading a URDF strictly, and the checks its elements must pass before yourdfpy reads it.

A damaged file must not load as a smaller robot: yourdfpy falls back to lxml's recovering
parser, which drops whatever follows a syntax error. So the XML is parsed here without
recovery, never expanding entities (no entity bombs, no external entities) and never
touching the network; then every element phadapt reads is checked where it is written,
each refusal one line naming the file and the line.
"""

import difflib
import math
import os

#: The largest link mass (kg) or inertia entry (kg m^2) a URDF may state: far above any
#: robot's, far below the values that overflow the mass matrix's checks.
MAX_MAGNITUDE = 1e12

JOINT_TYPES = ("revolute", "continuous", "prismatic", "fixed", "floating", "planar")
INERTIA_ENTRIES = ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")


class URDFError(ValueError):
    """A URDF file that cannot be read as a robot (the command line exits with status 2)."""


def read_urdf_xml(path):
    """The checked ``<robot>`` element of the URDF at `path` (an lxml element).

    **Raises:** `URDFError` for a path that is not a file, XML that is not well formed,
    entity declarations, or elements that break the checks of `check_robot_element`.
    """
    from lxml import etree

    if not os.path.isfile(path):
        raise URDFError(f"{path}: not a file.")
    # Nothing but the file itself is read: no entity expansion, DTD or network access,
    # and lxml's cap on a tree's size stays on.
    hardened = dict(resolve_entities=False, load_dtd=False, no_network=True, huge_tree=False)
    parser = etree.XMLParser(remove_comments=True, remove_blank_text=True, **hardened)
    try:
        tree = etree.parse(os.fspath(path), parser)
    except etree.XMLSyntaxError as error:
        raise URDFError(f"{path}: not well-formed XML: {error.msg}.") from None
    dtd = tree.docinfo.internalDTD
    if dtd is not None and any(True for _ in dtd.iterentities()):
        raise URDFError(
            f"{path}: declares XML entities (<!ENTITY ...>), which a URDF is read without "
            "expanding; write their values out."
        )
    root = tree.getroot()
    check_robot_element(root, _Where(path))
    return root


class _Where:
    """The ``"<file>: line <n>: "`` prefix of the messages about one element."""

    def __init__(self, path):
        self.path = path

    def __call__(self, element, message: str) -> URDFError:
        return URDFError(f"{self.path}: line {element.sourceline}: {message}")


def check_robot_element(root, where) -> None:
    """Refuse a ``<robot>`` whose links or joints yourdfpy would misread or drop: missing
    or repeated names, joints to undeclared links, a link with two parent joints,
    ``<inertial>`` without a finite ``<mass>`` in ``[0, MAX_MAGNITUDE]`` and a finite,
    complete ``<inertia>``, origins and axes that are not 3 finite numbers, and joint
    limits that are not finite or have ``lower > upper``."""
    if root.tag != "robot":
        raise where(root, f"the root element is <{root.tag}>, not <robot>.")
    _name(root, where)
    links = _unique_names(root.findall("link"), "link", where)
    joints = _unique_names(root.findall("joint"), "joint", where)
    parent_of = {}
    for name, element in joints.items():
        kind = element.get("type")
        if kind not in JOINT_TYPES:
            raise where(element, f"joint {name!r} has type {kind!r}, not one of {JOINT_TYPES}.")
        for end in ("parent", "child"):
            tag = element.find(end)
            link = None if tag is None else tag.get("link")
            if not link:
                raise where(element, f'joint {name!r} has no <{end} link="..."/>.')
            if link not in links:
                close = difflib.get_close_matches(link, list(links), n=3)
                hint = f" Did you mean {close}?" if close else ""
                raise where(
                    tag, f"joint {name!r}: its {end} link {link!r} is not declared.{hint}"
                )
        child = element.find("child").get("link")
        if child in parent_of:
            raise where(
                element,
                f"link {child!r} is the child of two joints, {parent_of[child]!r} and "
                f"{name!r}: a URDF is a tree.",
            )
        parent_of[child] = name
        _vector(element.find("origin"), ("xyz", "rpy"), f"joint {name!r}", where)
        _vector(element.find("axis"), ("xyz",), f"joint {name!r}", where)
        _limit(element.find("limit"), name, where)
    for name, element in links.items():
        inertial = element.find("inertial")
        if inertial is not None:
            _inertial(inertial, name, where)


def _name(element, where) -> str:
    name = element.get("name")
    if not name:
        raise where(element, f'<{element.tag}> has no name="...".')
    return name


def _unique_names(elements, kind, where) -> dict:
    named = {}
    for element in elements:
        name = _name(element, where)
        if name in named:
            raise where(
                element,
                f"{kind} name {name!r} is used twice (first on line {named[name].sourceline}).",
            )
        named[name] = element
    return named


def _number(element, attribute, owner, where, *, required=True) -> float | None:
    text = element.get(attribute)
    if text is None:
        if required:
            raise where(element, f'{owner}: <{element.tag}> has no {attribute}="...".')
        return None
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not math.isfinite(value):
        raise where(
            element,
            f"{owner}: <{element.tag} {attribute}> must be a finite number, got {text!r}.",
        )
    return value


def _vector(element, attributes, owner, where) -> None:
    """Each of `attributes` of `element` (if both are there) is 3 finite numbers."""
    if element is None:
        return
    for attribute in attributes:
        text = element.get(attribute)
        if text is None:
            continue
        try:
            values = [float(v) for v in text.split()]
        except ValueError:
            values = []
        if len(values) != 3 or not all(math.isfinite(v) for v in values):
            raise where(
                element,
                f"{owner}: <{element.tag} {attribute}> must be 3 finite numbers, got {text!r}.",
            )


def _limit(element, joint, where) -> None:
    if element is None:
        return
    owner = f"joint {joint!r}"
    lower = _number(element, "lower", owner, where, required=False)
    upper = _number(element, "upper", owner, where, required=False)
    if lower is not None and upper is not None and lower > upper:
        raise where(element, f"{owner}: lower limit {lower} > upper limit {upper}.")


def _inertial(inertial, link, where) -> None:
    owner = f"link {link!r}"
    _vector(inertial.find("origin"), ("xyz", "rpy"), owner, where)
    for tag in ("mass", "inertia"):
        if inertial.find(tag) is None:
            raise where(inertial, f"{owner}: <inertial> has no <{tag}>.")
    mass = _number(inertial.find("mass"), "value", owner, where)
    if not 0 <= mass <= MAX_MAGNITUDE:
        raise where(
            inertial.find("mass"),
            f"{owner}: the mass must be >= 0 and at most {MAX_MAGNITUDE:g} kg, got {mass:g}.",
        )
    inertia = inertial.find("inertia")
    for entry in INERTIA_ENTRIES:
        value = _number(inertia, entry, owner, where)
        if abs(value) > MAX_MAGNITUDE:
            raise where(
                inertia,
                f"{owner}: inertia entries must be at most "
                f"{MAX_MAGNITUDE:g} kg m^2 in size, got {entry}={value:g}.",
            )
