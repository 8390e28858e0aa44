"""Python (custom) factors without the O(graph) cost of gtsam's CustomFactor.

gtsam's Python ``CustomFactor`` hands its callback a *copy* of the Values it is
evaluated at. Inside iSAM2, or a whole-graph ``linearize``, that is the whole
graph's Values, so each evaluation costs O(states): py-spy measured 87 % of a
2 h online run in that copy, and the online estimator fell to 16x real time.

``FrozenFactors``: custom factors enter iSAM2 linearised on their own values (a
``LinearContainerFactor``, pure C++), at iSAM2's linearisation point, and are
linearised again when iSAM2 relinearises one of their variables. (The batch
smoother keeps them as they are: evaluating them on their own values there was
measured slower, 9.9-10.5 s against 8.1-8.5 s for 30 min.)
"""

from __future__ import annotations

from typing import Callable

import gtsam

# value type of each key symbol of the star-inertial graph
_VALUE_GETTERS = {
    "x": "atPose3", "v": "atVector", "b": "atConstantBias", "g": "atPoint3",
    "m": "atRot3", "z": "atVector", "c": "atConstantBias",
}


def _symbol(key: int) -> str:
    return chr(gtsam.Symbol(key).chr())


def local_values(keys, *sources: gtsam.Values) -> gtsam.Values:
    """A Values with just ``keys``, each from the first of ``sources`` that has it."""
    out = gtsam.Values()
    for key in keys:
        getter = _VALUE_GETTERS[_symbol(key)]
        src = next(src for src in sources if src.exists(key))
        out.insert(key, getattr(src, getter)(key))
    return out


def frozen(factor: gtsam.NonlinearFactor, lin_values: gtsam.Values) -> gtsam.NonlinearFactor:
    """A custom factor as a linear factor about ``lin_values``; built-in factors pass through."""
    if not isinstance(factor, gtsam.CustomFactor):
        return factor
    return gtsam.LinearContainerFactor(factor.linearize(lin_values), lin_values)


# update(graph, values, stamps, remove factor indices, keys to eliminate last) -> (new factor indices, marked keys)
Update = Callable[..., tuple[list[int], list[int]]]


class FrozenFactors:
    """The custom factors of an iSAM2 estimator, each frozen at iSAM2's own linearisation point.

    iSAM2 linearises a factor when it is added, at its linearisation point ``theta``,
    and again whenever it relinearises one of the factor's variables (which also
    resets a robust loss's weight). A frozen factor does the same: linearised at
    theta when added, and again at the new theta, in an update of its own, after
    iSAM2 has moved theta for one of its variables (iSAM2 marks every key it
    relinearises). Extrapolating it linearly instead is not enough: the Pose3 chart
    couples rotation and translation, and after an unknown start's 250 km, 2 deg
    relinearisation a barometer factor was off by 36 sigma (measured: the consumer
    flight's online sigma collapsed from 20 km to 30 m and the estimate diverged).
    """

    def __init__(self):
        self._entries: dict[int, tuple[gtsam.CustomFactor, gtsam.Values]] = {}  # iSAM2 index -> (factor, theta)
        self._by_key: dict[int, set[int]] = {}  # key -> iSAM2 indices of the frozen factors on it

    def update(self, update: Update, theta: Callable[[], gtsam.Values], graph: gtsam.NonlinearFactorGraph,
               values: gtsam.Values, stamps: dict, last: list[int] | None = None) -> None:
        """``update`` (see Update) with the custom factors of ``graph`` frozen; ``theta()``: the
        estimator's linearisation point; ``values``: the new states, kept last in the refreeze
        (``last``: the keys to eliminate last in the first update, default iSAM2's)."""
        online = gtsam.NonlinearFactorGraph()
        added = []
        for i in range(graph.size()):
            f = graph.at(i)
            if isinstance(f, gtsam.CustomFactor):
                lin = local_values(f.keys(), values, theta())
                added.append((online.size(), f, lin))
                f = frozen(f, lin)
            online.add(f)
        indices, marked = update(online, values, stamps, [], last)
        for i, f, lin in added:
            self._add(indices[i], f, lin)
        # one more update at most: iSAM2's next relinearisation check is relinearizeSkip updates away
        stale = self._relinearised(theta(), marked)
        if stale:
            again, entries = gtsam.NonlinearFactorGraph(), []
            for index in stale:
                f, _ = self._remove(index)
                lin = local_values(f.keys(), theta())
                entries.append((f, lin))
                again.add(frozen(f, lin))
            indices, _ = update(again, gtsam.Values(), {}, stale, list(values.keys()))
            for index, (f, lin) in zip(indices, entries):
                self._add(index, f, lin)

    def _add(self, index: int, f: gtsam.CustomFactor, lin: gtsam.Values) -> None:
        self._entries[index] = (f, lin)
        for key in lin.keys():
            self._by_key.setdefault(key, set()).add(index)

    def _remove(self, index: int) -> tuple[gtsam.CustomFactor, gtsam.Values]:
        entry = self._entries.pop(index)
        for key in entry[1].keys():
            self._by_key[key].discard(index)
        return entry

    def _relinearised(self, theta: gtsam.Values, marked) -> list[int]:
        """The frozen factors on a marked key that are no longer at iSAM2's linearisation point.

        A factor with a key gone from theta was marginalised by a fixed-lag smoother (which
        keeps its information in a prior of its own): it is forgotten here.
        """
        candidates = set()
        for key in marked:
            candidates |= self._by_key.get(key, set())
        stale = []
        for i in sorted(candidates):
            keys = self._entries[i][1].keys()
            if not all(theta.exists(key) for key in keys):
                self._remove(i)
            elif not self._entries[i][1].equals(local_values(keys, theta), 0.0):
                stale.append(i)
        return stale
