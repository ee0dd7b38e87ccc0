"""One part's solidified stack along z for the virtual machine (:class:`Stack`): its nodes, each
with exact sums over its layers for the part and its supports, how deep nodes merge, and where
supports join the part.
"""

from __future__ import annotations

import numpy as np

from planner.config.virtual import VirtualParams

# Field order of a node record; also the order in a saved state.
FIELDS = (
    "lo", "hi",
    "m_p", "rg_p", "rl_p", "sd_p",
    "m_s", "rg_s", "rl_s", "sd_s",
    "j_same", "j_down", "j_up",
    "t_p", "t_s",
)


class Stack:
    """The nodes of one part, bottom to top, as Python lists (cheap to append and merge).

    Units SI (m, kg, K). Node i covers layers lo..hi (1-based, inclusive) of one part; node 0 sits on
    the plate and the last node is the layer being built (powder until exposed). Every node carries
    two regions that share its layer range: the part (area A_j of each layer j) and the part's
    supports (area S_j, possibly zero). For each region a node keeps exact sums over its layers:

        mass   = sum rho t A_j                        storage (c_p(T) times this)
        r_geo  = sum t / A_j            [1/m]          series resistance, divided by k(T)
        r_lo   = mass-weighted resistance from the node's bottom face to its layers [1/m]
        side   = sum perimeter_j t      [m^2]          face to the surrounding powder

    r_lo is what makes a merged node honest: with a steady flux through the node, its mean
    (mass-weighted) temperature lies r_lo / k above the bottom face and (r_geo - r_lo) / k below the
    top face. For one layer r_lo = r_geo / 2 (the usual finite-volume half cell); for a merged node
    whose layers widen upwards (the totem's neck) the mass sits high and most of the resistance lies
    below it, which a half-and-half split would get wrong by up to a factor of two.

    Supports join the part where their area changes (docs/virtual-machine.md, "Supports"): where
    S drops from layer j-1 to j the walls that end at j-1 touch part layer j ("down" joint at the
    node holding j); where S grows, the new walls stand on part layer j-1 ("up" joint). Joints
    inside one merged node link its own part and support regions ("same").
    """

    def __init__(self, geometry: dict[str, np.ndarray], params: VirtualParams):
        self.geometry = geometry
        self.params = params
        self.n_layers = len(geometry["area_m2"])
        self.has_supports = bool(np.any(geometry["support_area_m2"] > 0.0))
        self.nodes: dict[str, list] = {f: [] for f in FIELDS}

    # -- building -------------------------------------------------------------------------------

    def add_layer(self, k: int, t_k: float) -> None:
        """Append layer k (1-based) on top as one node at temperature t_k [K] (both regions)."""
        g, rho, t = self.geometry, self.params.density_kg_per_m3, self.geometry["layer_m"]
        a, s = float(g["area_m2"][k - 1]), float(g["support_area_m2"][k - 1])
        nd = self.nodes
        nd["lo"].append(k)
        nd["hi"].append(k)
        nd["m_p"].append(rho * t * a)
        nd["rg_p"].append(t / a)
        nd["rl_p"].append(0.5 * t / a)
        nd["sd_p"].append(float(g["contour_m"][k - 1]) * t)
        if s > 0.0:
            nd["m_s"].append(rho * t * s)
            nd["rg_s"].append(t / s)
            nd["rl_s"].append(0.5 * t / s)
            nd["sd_s"].append(float(g["support_contour_m"][k - 1]) * t)
        else:
            for f in ("m_s", "rg_s", "rl_s", "sd_s"):
                nd[f].append(0.0)
        s_below = float(g["support_area_m2"][k - 2]) if k >= 2 else 0.0
        nd["j_same"].append(0.0)
        nd["j_down"].append(max(s_below - s, 0.0) if k >= 2 else 0.0)
        nd["j_up"].append(max(s - s_below, 0.0) if k >= 2 else 0.0)
        nd["t_p"].append(t_k)
        nd["t_s"].append(t_k)

    def allowed_layers(self, depth: int) -> int:
        """Most layers a node whose top lies ``depth`` layers below the top layer may hold."""
        extra = depth - int(self.params.fine_layers)
        if extra < 0 or self.params.merge_growth == 0.0:
            return 1
        return 1 + int(self.params.merge_growth * extra)

    def merge(self) -> int:
        """Merge neighbouring deep nodes where :meth:`allowed_layers` permits; returns the count.

        One sweep from the top down after each new layer keeps node sizes growing roughly
        geometrically with depth (about log(n) / log(1 + merge_growth) nodes below the fine
        zone). Merging conserves each region's enthalpy exactly.
        """
        nd = self.nodes
        top = nd["hi"][-1]
        merged = 0
        i = len(nd["lo"]) - 2
        while i >= 1:
            size = nd["hi"][i] - nd["lo"][i - 1] + 1
            if size <= self.allowed_layers(top - nd["hi"][i]):
                self._merge_pair(i - 1, i)
                merged += 1
            i -= 1
        return merged

    def _merge_pair(self, a: int, b: int) -> None:
        """Merge node b (above) into node a (below)."""
        nd, p = self.nodes, self.params
        for r in ("p", "s"):
            ma, mb = nd["m_" + r][a], nd["m_" + r][b]
            m = ma + mb
            if m > 0.0:
                h = (ma * p.enthalpy(nd["t_" + r][a]) + mb * p.enthalpy(nd["t_" + r][b])) / m
                nd["t_" + r][a] = float(p.temperature(h))
                nd["rl_" + r][a] = (ma * nd["rl_" + r][a] + mb * (nd["rg_" + r][a] + nd["rl_" + r][b])) / m
            nd["m_" + r][a] = m
            nd["rg_" + r][a] += nd["rg_" + r][b]
            nd["sd_" + r][a] += nd["sd_" + r][b]
        nd["j_same"][a] += nd["j_same"][b] + nd["j_down"][b] + nd["j_up"][b]
        nd["hi"][a] = nd["hi"][b]
        for f in FIELDS:
            del nd[f][b]

    # -- state ------------------------------------------------------------------------------------

    def arrays(self) -> dict[str, np.ndarray]:
        return {f: np.array(v, dtype=np.int64 if f in ("lo", "hi") else float) for f, v in self.nodes.items()}

    def load(self, arrays: dict[str, np.ndarray]) -> None:
        self.nodes = {
            f: [int(x) for x in arrays[f]] if f in ("lo", "hi") else [float(x) for x in arrays[f]]
            for f in FIELDS
        }

    def __len__(self) -> int:
        return len(self.nodes["lo"])
