"""Refinement: a tree improved by the return of its episodes, within a size.

CQI grows a tree from Q estimates; a user judges it by its return at a size small enough to
read. :func:`refine` searches the trees near the one it is given, judging every candidate on
the return of fixed *search* episodes (:class:`cqi.training.judge.Judge`: thousands of
candidates a second on an environment with compiled dynamics; on one stepped from Python, the
episodes a candidate plays exactly as the current tree did are replayed, not run:
:mod:`cqi.tailor.replay`), and keeps a candidate only when separate *validation* episodes agree.
The moves, tried in turn until a whole round changes
nothing (or the budget ends):

1. **reward pruning**: a branch collapsed into one leaf (each action tried) when the return does
   not drop: the size shrinks at no cost;
2. **leaf actions**: every other action of every leaf;
3. **tests**: every branch's feature and threshold replaced by every feature at quantiles of the
   states that reach the branch;
4. **thresholds together** by CMA-ES (the ``cma`` package), each scaled by the spread of the
   states at its branch;
5. **action values** (a ``Box`` action space, greedy judging): every leaf's continuous action
   at once by CMA-ES, each leaf free to leave the recorded grid (``action_bins``) for a value of
   its own; the refined tree's action set is the grid plus the values its leaves took;
6. **splits** within ``max_nodes``: a leaf split by the test and pair of actions that give the
   most return, or grown two levels at once (a conjunction of two tests, which no single split
   finds when neither split alone pays);
7. **re-growing**: a subtree collapsed and grown again, split by split, by return (building that
   is not additive: the paper's future work).

A move is *accepted* when it raises the search return, or keeps it with fewer nodes, and the
validation return is at least the current tree's. So the validation return never falls and the
refined tree is never worse on validation than the tree given (when that tree has more than
``max_nodes`` nodes it is first pruned to fit, by the collapses that cost least on the search
episodes, and that pruned tree is the one the guarantee is against; ``before`` still reports
the given tree's returns). Everything is seeded: the same seed and budget give the same tree.
Bounded by ``seconds`` the search stops when the time is up, so how far it got depends on the
machine; ``max_trees`` (a budget in judged trees; the batch of candidates under way when it is
spent is finished) does not.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from cqi.core.actions import ActionSet
from cqi.core.checks import check_int, check_real, check_seed
from cqi.core.processes import run_jobs
from cqi.core.seeding import REFINE, REFINE_VALIDATE, env_seed, resolve_seed, stream
from cqi.policy.tree_policy import TreePolicy
from cqi.tailor import shapes
from cqi.tailor.replay import Replay
from cqi.tailor.shapes import Branch, Flat, Leaf, Path, Shape
from cqi.training.judge import Judge, remakeable
from cqi.training.loop import check_env

MOVES = ("prune", "actions", "tests", "thresholds", "values", "split", "regrow")
QUANTILES = 12  # thresholds tried per feature at a node, at quantiles of the states there
MAX_SPLITS = 3_000  # the most one-level splits one split move judges (drawn at random when there are more)
MAX_GROWTHS = 2_000  # the most two-level growths one split move judges, likewise
STATES = 200_000  # the most observations a search looks at for thresholds
RACE_EPISODES = 40  # from this many search episodes on, candidates are raced (see Search.search_returns)


@dataclass(frozen=True)
class Move:
    """One accepted change: what it did, where, and the returns before and after it."""

    kind: str
    where: str
    search: tuple[float, float]
    validation: tuple[float, float]
    nodes: tuple[int, int]

    def to_dict(self) -> dict[str, Any]:
        return dict(
            kind=self.kind, where=self.where, search=list(self.search), validation=list(self.validation),
            nodes=list(self.nodes),
        )  # fmt: skip


@dataclass(frozen=True)
class Refinement:
    """What :func:`refine` did: the refined policy, the returns before and after on the search
    and validation episodes, and every accepted move."""

    policy: TreePolicy
    before: float  # the given tree's mean validation return
    after: float  # the refined tree's
    search_before: float
    search_after: float
    nodes_before: int
    nodes_after: int
    moves: list[Move] = field(default_factory=list)
    trees_judged: int = 0
    seconds: float = 0.0
    seed: int = 0
    engine: str = "compiled"
    search_episodes: int = 0
    validation_episodes: int = 0
    restart: int = 0

    @property
    def gain(self) -> float:
        """Validation return gained (never negative for a tree that fitted ``max_nodes``)."""
        return self.after - self.before

    def table(self) -> str:
        """The before/after table ``cqi refine`` prints."""
        rows = [
            ("", "before", "after"),
            ("nodes", str(self.nodes_before), str(self.nodes_after)),
            (
                f"search return ({self.search_episodes} episodes)",
                f"{self.search_before:.2f}",
                f"{self.search_after:.2f}",
            ),
            (f"validation return ({self.validation_episodes} others)", f"{self.before:.2f}", f"{self.after:.2f}"),
        ]
        width = [max(len(r[i]) for r in rows) for i in range(3)]
        return "\n".join(f"{r[0]:<{width[0]}}  {r[1]:>{width[1]}}  {r[2]:>{width[2]}}" for r in rows)

    def record(self) -> dict[str, Any]:
        """JSON-ready summary (for a policy's metadata and metrics.json): what was done, not how
        long it took, so that the same seed writes the same file."""
        return dict(
            before=self.before, after=self.after, search_before=self.search_before, search_after=self.search_after,
            nodes_before=self.nodes_before, nodes_after=self.nodes_after, moves=len(self.moves),
            trees_judged=self.trees_judged, seed=self.seed, engine=self.engine,
            search_episodes=self.search_episodes, validation_episodes=self.validation_episodes,
            restart=self.restart,
        )  # fmt: skip


class OutOfBudget(Exception):
    """The search's budget (time or trees judged) is spent."""


class Search:
    """The state of one refinement: the current tree, its returns, the judges and the budget."""

    def __init__(
        self,
        search: Judge,
        validation: Judge,
        action_set: ActionSet | None,
        n_actions: int,
        max_nodes: int,
        rng: np.random.Generator,
        deadline: float,
        max_trees: int | None,
        progress: Callable[[int], None] | None,
        offer_every: int | None = None,
    ) -> None:
        self.search, self.validation = search, validation
        self.offer_every = offer_every
        self.n_actions, self.max_nodes, self.rng = n_actions, max_nodes, rng
        self.deadline, self.max_trees, self.progress = deadline, max_trees, progress
        self.base = action_set  # the given tree's actions (a Box action space), kept in every table
        self.table: np.ndarray | None = None  # the current tree's actions once their values were tuned
        self.judged = 0
        self.moves: list[Move] = []
        self.shape: Shape = Leaf(0, (0.0,) * n_actions)
        self.s = self.v = -math.inf
        self._states: tuple[Shape, np.ndarray] | None = None
        self._first: tuple[Shape, np.ndarray] | None = None
        self.replay = Replay(search) if search.engine == "python" else None

    # -- judging ------------------------------------------------------------------------------
    def spend(self, n: int) -> None:
        if time.monotonic() > self.deadline or (self.max_trees is not None and self.judged >= self.max_trees):
            raise OutOfBudget
        self.judged += n
        if self.progress is not None:
            self.progress(n)

    def run(self, flats: list[Flat], stop: int, table: np.ndarray | None, start: int = 0) -> np.ndarray:
        """The returns of ``flats`` (acting from ``table``) on search episodes ``start..stop-1``:
        judged, or replayed from the current tree's trace where a tree acts as it does
        (:mod:`cqi.tailor.replay`; the python engine, where episodes are dear)."""
        if self.replay is None:  # compiled: a whole batch costs little, and runs from the first episode
            return self.search.judge(flats, stop, table).returns[:, start:]
        self.replay.trace(shapes.flat(self.shape), self.table)
        return self.replay.returns(flats, range(start, stop), table)

    def search_returns(self, candidates: list[Shape], table: np.ndarray | None = None) -> np.ndarray:
        """Each candidate's mean search return, raced: a candidate clearly worse than the current
        tree on the first quarter of the search episodes (its returns there minus the current
        tree's, episode by episode, average below zero by more than two standard errors) is not
        run on the rest, and scores its quarter's mean minus 1e12 (below every full score,
        ordered among the dropped). Paired on the same episodes, the test is sharp even where
        returns vary much from one start to the next. ``table``: the actions the candidates act
        from (default: the current tree's); given, the candidates are judged in one batch."""
        out = np.empty(len(candidates))
        n = self.search.n_episodes
        first = n // 4 if n >= RACE_EPISODES else n
        batch = 256 if table is None else max(1, len(candidates))
        table = self.table if table is None else table
        for i in range(0, len(candidates), batch):
            flats = [shapes.flat(c) for c in candidates[i : i + batch]]
            self.spend(len(flats))
            returns = self.run(flats, first, table)
            scores = returns.mean(axis=1)
            if first < n:
                gap = returns - self.returns_first()
                bound = gap.mean(axis=1) + 2.0 * gap.std(axis=1) / math.sqrt(first)
                ahead = np.flatnonzero(bound >= 0.0)
                scores -= 1e12
                if len(ahead):
                    rest = self.run([flats[k] for k in ahead], n, table, start=first)
                    scores[ahead] = np.concatenate([returns[ahead], rest], axis=1).mean(axis=1)
            out[i : i + len(flats)] = scores
        return out

    def start(self, shape: Shape) -> None:
        self.shape = shape
        self.s = float(self.run([shapes.flat(shape)], self.search.n_episodes, None).mean(axis=1)[0])
        self.v = float(self.validation.means([shapes.flat(shape)])[0])
        self._states = None

    def returns_first(self) -> np.ndarray:
        """The current tree's returns on the first quarter of the search episodes (racing)."""
        if self._first is None or self._first[0] != self.shape:
            n = self.search.n_episodes
            first = n // 4 if n >= RACE_EPISODES else n
            self._first = (self.shape, self.run([shapes.flat(self.shape)], first, self.table)[0])
        return self._first[1]

    def states(self) -> np.ndarray:
        """The states the current tree meets on the search episodes."""
        if self._states is None or self._states[0] != self.shape:
            states = None
            if self.replay is not None:  # the trace's, when it kept them all (the first STATES)
                self.replay.trace(shapes.flat(self.shape), self.table)
                states = self.replay.first_states(STATES)
            if states is None:
                states = self.search.states(shapes.flat(self.shape), limit=STATES, table=self.table)
            self._states = (self.shape, states)
        return self._states[1]

    # -- accepting ----------------------------------------------------------------------------
    def offer(
        self,
        kind: str,
        candidates: list[tuple[Shape, str]],
        scores: np.ndarray | None = None,
        table: np.ndarray | None = None,
    ) -> bool:
        """Accept the best of ``candidates`` that beats the current tree on the search episodes
        (more return, or as much with fewer nodes) and is not worse on validation; the search's
        best few are checked on validation, best first. True if one was accepted. ``table``: the
        actions the candidates act from, when they are not the current tree's. With
        ``offer_every`` k, more than k candidates (unscored) are offered k at a time in a random
        order, until one batch gives a move."""
        if not candidates:
            return False
        every = self.offer_every
        if scores is None and every is not None and len(candidates) > every:
            order = self.rng.permutation(len(candidates))
            return any(
                self.offer(kind, [candidates[k] for k in order[i : i + every]], None, table)
                for i in range(0, len(candidates), every)
            )
        if scores is None:
            scores = self.search_returns([c for c, _ in candidates], table)
        sizes = np.array([shapes.size(c) for c, _ in candidates])
        n = shapes.size(self.shape)
        better = (scores > self.s) | ((scores == self.s) & (sizes < n))
        order = [i for i in np.lexsort((np.arange(len(sizes)), sizes, -scores)) if better[i]][:4]
        if not order:
            return False
        self.spend(len(order))
        checked = self.validation.means(
            [shapes.flat(candidates[i][0]) for i in order], table=self.table if table is None else table
        )
        for i, v in zip(order, checked, strict=True):
            if v >= self.v:
                shape, where = candidates[i]
                self.moves.append(Move(kind, where, (self.s, float(scores[i])), (self.v, float(v)), (n, int(sizes[i]))))
                self.shape, self.s, self.v = shape, float(scores[i]), float(v)
                if table is not None:
                    self.adopt(table)
                self._states = None
                return True
        return False

    # -- moves --------------------------------------------------------------------------------
    def leaf_for(self, node: Shape, action: int) -> Leaf:
        leaves = shapes.leaves_under(node)
        return Leaf(action, tuple(np.mean([leaf.q for leaf in leaves], axis=0).tolist()))

    def prune(self) -> bool:
        """A branch collapsed into a leaf (each action tried), or replaced by one of its sides."""
        candidates = []
        for p, s in shapes.walk(self.shape):
            if isinstance(s, Branch):
                candidates += [
                    (shapes.replaced(self.shape, p, self.leaf_for(s, a)), f"node {fmt(p)} -> leaf {a}")
                    for a in range(self.n_actions)
                ]
                candidates += [
                    (shapes.replaced(self.shape, p, side), f"node {fmt(p)} -> its {name} side")
                    for name, side in (("left", s.left), ("right", s.right))
                ]
        return self.offer("prune", candidates)

    def actions(self) -> bool:
        """Every other action of every leaf."""
        candidates = [
            (shapes.replaced(self.shape, p, Leaf(a, s.q)), f"leaf {fmt(p)}: action {s.action} -> {a}")
            for p, s in shapes.walk(self.shape)
            if isinstance(s, Leaf)
            for a in range(self.n_actions)
            if a != s.action
        ]
        return self.offer("actions", candidates)

    def thresholds_at(self, rows: np.ndarray, f: int, quantiles: int = QUANTILES) -> np.ndarray:
        """Thresholds to try on feature ``f`` at a node that the states ``rows`` reach."""
        values = self.states()[rows, f]
        if len(values) < 2:
            return np.zeros(0)
        cuts = np.unique(np.quantile(values, np.arange(1, quantiles + 1) / (quantiles + 1)))
        return cuts[np.isfinite(cuts)]

    def tests(self) -> bool:
        """Every branch's test replaced by another feature or threshold."""
        f = shapes.flat(self.shape)
        rows = shapes.reaching(f, self.states())
        candidates = []
        for i, p in enumerate(f.paths):
            if f.feature[i] < 0:
                continue
            s = shapes.at(self.shape, p)
            assert isinstance(s, Branch)
            for feature in range(self.states().shape[1]):
                for t in self.thresholds_at(rows[i], feature):
                    if feature != s.feature or t != s.threshold:
                        new = Branch(feature, float(t), s.left, s.right)
                        candidates.append((shapes.replaced(self.shape, p, new), f"node {fmt(p)}: x{feature} < {t:.4g}"))
        return self.offer("tests", self.at_most(candidates, MAX_SPLITS))

    def split(self) -> bool:
        """A leaf split by the test and actions with the most return, or grown two levels at once."""
        return self.offer("split", self.growths(()))

    def growths(self, at: Path) -> list[tuple[Shape, str]]:
        """The current tree with one of its leaves under ``at`` split in two, or grown two levels
        at once (a test whose one side keeps the leaf's action and whose other side is split
        again: a conjunction that one split at a time cannot find when neither split alone pays;
        within ``max_nodes``; at most :data:`MAX_SPLITS` and :data:`MAX_GROWTHS` of them, drawn at
        random when there are more (a big tree with many actions has tens of thousands)."""
        n = shapes.size(self.shape)
        f = shapes.flat(self.shape)
        rows = shapes.reaching(f, self.states())
        singles, doubles = [], []
        for i, p in enumerate(f.paths):
            if f.feature[i] >= 0 or p[: len(at)] != at:
                continue
            leaf = shapes.at(self.shape, p)
            assert isinstance(leaf, Leaf)
            pairs = self.action_pairs(leaf.action)
            features = range(self.states().shape[1])
            if n + 2 <= self.max_nodes:
                for g in features:
                    for t in self.thresholds_at(rows[i], g):
                        for a, b in pairs:
                            new = Branch(g, float(t), Leaf(a, leaf.q), Leaf(b, leaf.q))
                            where = f"leaf {fmt(p)} split on x{g} < {t:.4g} ({a} | {b})"
                            singles.append((shapes.replaced(self.shape, p, new), where))
            if n + 4 <= self.max_nodes:
                cuts = [(g, t) for g in features for t in self.thresholds_at(rows[i], g, 6)]
                for g1, t1 in cuts:
                    for g2, t2 in cuts:
                        for a, b in pairs:
                            inner = Branch(g2, float(t2), Leaf(a, leaf.q), Leaf(b, leaf.q))
                            for kids in ((inner, leaf), (leaf, inner)):
                                new = Branch(g1, float(t1), *kids)
                                where = f"leaf {fmt(p)} grown: x{g1} < {t1:.4g}, then x{g2} < {t2:.4g} ({a} | {b})"
                                doubles.append((shapes.replaced(self.shape, p, new), where))
        return self.at_most(singles, MAX_SPLITS) + self.at_most(doubles, MAX_GROWTHS)

    def at_most(self, candidates: list[tuple[Shape, str]], n: int) -> list[tuple[Shape, str]]:
        """``candidates``, or ``n`` of them drawn at random (in their order) when there are more."""
        if len(candidates) <= n:
            return candidates
        keep = np.sort(self.rng.choice(len(candidates), n, replace=False))
        return [candidates[k] for k in keep]

    def action_pairs(self, action: int) -> list[tuple[int, int]]:
        """The actions two new leaves may take: every different pair (for many actions, those that
        keep the split leaf's action on one side)."""
        n = self.n_actions
        if n <= 4:
            return [(a, b) for a in range(n) for b in range(n) if a != b]
        return [(action, b) for b in range(n) if b != action] + [(a, action) for a in range(n) if a != action]

    def regrow(self) -> bool:
        """A subtree collapsed into its best leaf, then grown again (as ``split`` grows, up to its
        size) by return; offered whole."""
        given = self.shape
        for p, s in list(shapes.walk(given)):
            if not isinstance(s, Branch):
                continue
            budget = shapes.size(s)
            collapsed = [shapes.replaced(given, p, self.leaf_for(s, a)) for a in range(self.n_actions)]
            scores = self.search_returns(collapsed)
            try:
                self.shape = collapsed[int(np.argmax(scores))]
                current = float(scores.max())
                while True:
                    options = [o for o in self.growths(p) if shapes.size(shapes.at(o[0], p)) <= budget]
                    if not options:
                        break
                    scores = self.search_returns([c for c, _ in options])
                    k = int(np.argmax(scores))
                    if scores[k] <= current:
                        break
                    self.shape, current = options[k][0], float(scores[k])
                regrown = self.shape
            finally:
                self.shape = given
            if regrown != given and self.offer("regrow", [(regrown, f"subtree at {fmt(p)} regrown")]):
                return True
        return False

    def score(self, shape: Shape) -> float:
        return float(self.search_returns([shape])[0])

    def thresholds(self, generations: int = 40) -> bool:
        """Every threshold at once by CMA-ES, each in units of the spread of its branch's states:
        a run from a step of half a spread, then, if no candidate it found is kept, one from a
        step of two spreads (farther basins). The best few candidates of a run are offered."""
        f = shapes.flat(self.shape)
        branch = f.branches()
        if not branch:
            return False
        rows = shapes.reaching(f, self.states())
        states = self.states()
        x0 = np.array([f.threshold[i] for i in branch])
        scale = np.array([spread(states[rows[i], f.feature[i]], states[:, f.feature[i]]) for i in branch])
        paths = [f.paths[i] for i in branch]

        def candidate(z: np.ndarray) -> Shape:
            return shapes.with_thresholds(self.shape, {p: float(x0[k] + scale[k] * z[k]) for k, p in enumerate(paths)})

        if len(branch) == 1:
            return self.line_search(candidate)

        def offer(best: list[tuple[float, np.ndarray]], sigma: float) -> bool:
            offered = [(candidate(z), f"thresholds by CMA-ES (step {sigma:g})") for _, z in best]
            return self.offer("thresholds", offered, np.array([score for score, _ in best]))

        return self.cma_search(len(branch), lambda zs: self.search_returns([candidate(z) for z in zs]), offer,
                               generations)  # fmt: skip

    def cma_search(
        self,
        dims: int,
        scores_of: Callable[[list[np.ndarray]], np.ndarray],
        offer: Callable[[list[tuple[float, np.ndarray]], float], bool],
        generations: int,
    ) -> bool:
        """CMA-ES from the origin of ``dims`` coordinates (the current tree), ``scores_of`` judging
        a generation's points: a run from a step of 0.5, then, if ``offer`` keeps none of the best
        few points it found that beat the current tree, one from a step of 2 (farther basins)."""
        import cma

        popsize = max(8, 4 + int(3 * math.log(dims)))
        options = {
            "popsize": popsize, "seed": np.nan, "verbose": -9, "maxiter": generations, "tolflatfitness": 5,
            "randn": lambda *shape: self.rng.standard_normal(shape), "tolfun": 0.0, "tolx": 1e-6,
        }  # fmt: skip
        for sigma in (0.5, 2.0):
            es = cma.CMAEvolutionStrategy(np.zeros(dims), sigma, options)
            found: dict[bytes, tuple[float, np.ndarray]] = {}
            while not es.stop():
                zs = [np.asarray(z) for z in es.ask()]
                scores = scores_of(zs)
                es.tell(zs, (-scores).tolist())
                for z, score in zip(zs, scores.tolist(), strict=True):
                    if score > self.s:
                        found.setdefault(z.tobytes(), (score, z))
            best = sorted(found.values(), key=lambda t: -t[0])[:4]
            if best and offer(best, sigma):
                return True
        return False

    def line_search(self, candidate: Callable[[np.ndarray], Shape]) -> bool:
        """One threshold: a grid over +-3 spreads (CMA-ES needs two dimensions or more)."""
        zs = np.linspace(-3.0, 3.0, 61)
        scores = self.search_returns([candidate(np.array([z])) for z in zs])
        k = int(np.argmax(scores))
        return scores[k] > self.s and self.offer(
            "thresholds", [(candidate(np.array([zs[k]])), "threshold by line search")], scores[k : k + 1]
        )

    def values(self, generations: int = 40) -> bool:
        """Every leaf's continuous action at once by CMA-ES (a Box action space, judged greedily):
        leaf ``i``'s values start at its action's and move in units of a quarter of each
        dimension's range, clipped to the bounds; a run from a step of half a unit, then, if no
        candidate it found is kept, one from a step of two. A generation is judged in one call,
        each candidate acting from rows of its own in one table."""
        if self.base is None or self.search.epsilon > 0:
            return False
        f = shapes.flat(self.shape)
        leaves = f.leaves()
        paths = [f.paths[i] for i in leaves]
        x0 = self.current_table()[f.action[leaves]]  # one row per leaf
        low, high = self.base.low, self.base.high
        unit = np.where(high > low, (high - low) / 4.0, 0.0)
        n_leaves, d = x0.shape

        def rows(z: np.ndarray) -> np.ndarray:
            values = np.clip(x0 + unit * z.reshape(n_leaves, d), low, high)
            return values.astype(self.base.dtype).astype(np.float64)  # what the space's dtype holds

        def batch(zs: list[np.ndarray]) -> tuple[list[Shape], np.ndarray]:
            """Candidate ``c``'s leaf ``i`` acts from row ``c * n_leaves + i`` of one table."""
            trees = [
                shapes.with_actions(self.shape, {p: c * n_leaves + i for i, p in enumerate(paths)})
                for c in range(len(zs))
            ]
            return trees, np.concatenate([rows(z) for z in zs])

        dims = n_leaves * d
        if dims < 2:
            return self.values_line(batch)

        def offer(best: list[tuple[float, np.ndarray]], sigma: float) -> bool:
            trees, table = batch([z for _, z in best])
            offered = [(t, f"leaf action values by CMA-ES (step {sigma:g})") for t in trees]
            return self.offer("values", offered, np.array([score for score, _ in best]), table)

        return self.cma_search(dims, lambda zs: self.search_returns(*batch(zs)), offer, generations)

    def values_line(self, batch: Callable[[list[np.ndarray]], tuple[list[Shape], np.ndarray]]) -> bool:
        """One leaf of one value: a grid over +-2 units (CMA-ES needs two dimensions or more)."""
        zs = [np.array([z]) for z in np.linspace(-2.0, 2.0, 41)]
        trees, table = batch(zs)
        scores = self.search_returns(trees, table)
        k = int(np.argmax(scores))
        if scores[k] <= self.s:
            return False
        trees, table = batch([zs[k]])
        return self.offer("values", [(trees[0], "leaf action value by line search")], scores[k : k + 1], table)

    def current_table(self) -> np.ndarray:
        """The values of the current tree's actions (rows)."""
        assert self.base is not None
        return self.base.values if self.table is None else self.table

    def adopt(self, table: np.ndarray) -> None:
        """Make the current tree (whose leaves index ``table``) act from the given tree's actions
        followed by the new values its leaves took: one table, each row once. A leaf's Q values
        for a new row are those it had for the nearest old one (no learner estimated them)."""
        assert self.base is not None
        old = self.current_table()
        f = shapes.flat(self.shape)
        leaves = f.leaves()
        merged = [tuple(row) for row in self.base.values.tolist()]
        index = {row: k for k, row in enumerate(merged)}
        actions: dict[Path, int] = {}
        for i in leaves:
            row = tuple(table[f.action[i]].tolist())
            if row not in index:
                index[row] = len(merged)
                merged.append(row)
            actions[f.paths[i]] = index[row]
        new = np.array(merged, dtype=np.float64)
        nearest = self.base.with_values(old).nearest(new)
        q = {f.paths[i]: tuple(f.q[i][nearest].tolist()) for i in leaves}
        self.shape = shapes.with_actions(self.shape, actions, q)
        self.table = new if len(new) > self.base.n else None
        self.n_actions = len(new)
        self._states = self._first = None

    def action_set(self) -> ActionSet | None:
        """The refined tree's action set: None when its values were not tuned (the given one)."""
        if self.table is None or self.base is None:
            return None
        return self.base.with_values(self.table)

    def shrink_to(self, max_nodes: int) -> None:
        """Prune until the tree has at most ``max_nodes`` nodes, each time by the collapse that
        keeps the most search return (the refinement then starts from there)."""
        while shapes.size(self.shape) > max_nodes:
            options = [
                (shapes.replaced(self.shape, p, self.leaf_for(s, a)), f"node {fmt(p)} -> leaf {a} (to fit max_nodes)")
                for p, s in shapes.walk(self.shape)
                if isinstance(s, Branch)
                for a in range(self.n_actions)
            ]
            scores = self.run([shapes.flat(c) for c, _ in options], self.search.n_episodes, self.table).mean(axis=1)
            sizes = np.array([shapes.size(c) for c, _ in options])
            k = int(np.lexsort((-sizes, -scores))[0])
            n = shapes.size(self.shape)
            shape, where = options[k]
            v = float(self.validation.means([shapes.flat(shape)], table=self.table)[0])
            self.moves.append(Move("prune", where, (self.s, float(scores[k])), (self.v, v), (n, int(sizes[k]))))
            self.shape, self.s, self.v, self._states = shape, float(scores[k]), v, None


def spread(here: np.ndarray, everywhere: np.ndarray) -> float:
    """A scale for a threshold: the spread of the states at its node, else of all states, else 1."""
    for values in (here, everywhere):
        values = values[np.isfinite(values)]
        if len(values) >= 2:
            s = float(np.std(values))
            if s > 0:
                return s
    return 1.0


def fmt(path: Path) -> str:
    return "root" if not path else "".join("LR"[side] for side in path)


def refine(
    policy: TreePolicy,
    env: gym.Env,
    *,
    max_nodes: int,
    seconds: float | None = None,
    seed: int | None = None,
    max_trees: int | None = None,
    search_episodes: int = 200,
    validation_episodes: int = 200,
    epsilon: float = 0.0,
    max_steps: int | None = None,
    moves: tuple[str, ...] = MOVES,
    restart: int = 0,
    engine: str = "auto",
    workers: int | None = None,
    progress: Callable[[int], None] | None = None,
    offer_every: int | None = None,
) -> Refinement:
    """``policy`` improved by the return of its episodes on ``env``, with at most ``max_nodes``
    nodes (see the module docstring for the moves and the rule that accepts them).

    ``search_episodes`` and ``validation_episodes``: how many episodes judge every candidate and
    confirm a move (their seeds drawn from ``seed``, the two sets disjoint), run greedily unless
    ``epsilon`` says otherwise, and cut at ``max_steps`` (default: the environment's limit, else
    1,000). ``restart`` k > 0 searches on episodes of its own (the validation episodes are the
    seed's, the same for every restart: see :func:`refine_restarts`). ``seconds`` and
    ``max_trees`` bound the search (None: until a whole round of moves
    changes nothing); ``moves`` picks which moves it may use. ``engine`` and ``workers`` are the
    judge's (:class:`cqi.training.judge.Judge`): compiled on environments with compiled dynamics,
    else episodes spread over processes. ``progress(n)`` hears of every ``n`` trees judged.
    ``offer_every`` k (opt-in; None: every candidate judged, the best offered): a move with more than k
    candidates judges them in a random order, k at a time, and offers each batch's best as soon
    as it is judged, the first accepted ending the move (first improvement: more, smaller steps
    for the same trees judged, where one move's candidates number thousands).
    """
    if not isinstance(policy, TreePolicy):
        raise TypeError(f"refine needs a TreePolicy, got {type(policy).__name__}")
    check_env(policy, env)
    check_int("max_nodes", max_nodes, 1)
    if seconds is not None:
        check_real("seconds", seconds, 0.0, math.inf, low_open=True)
    if max_trees is not None:
        check_int("max_trees", max_trees, 1)
    check_int("search_episodes", search_episodes, 1, 100_000)
    check_int("validation_episodes", validation_episodes, 1, 100_000)
    if isinstance(moves, str):
        raise TypeError(f"moves must be a sequence of move names, such as ({moves!r},); got the string {moves!r}")
    unknown = sorted(set(moves) - set(MOVES))
    if unknown:
        raise ValueError(f"unknown moves {unknown}; the moves are {list(MOVES)}")
    seed = resolve_seed(check_seed(seed))
    check_int("restart", restart, 0)
    if offer_every is not None:
        check_int("offer_every", offer_every, 1)
    started = time.monotonic()
    validation_seeds, search_seeds, rng = episode_seeds(seed, restart, validation_episodes, search_episodes)
    common = dict(epsilon=epsilon, max_steps=max_steps, engine=engine, workers=workers, action_set=policy.action_set)
    with (
        Judge(env, search_seeds, explore_seed=int(rng.integers(2**63)), **common) as search,
        Judge(env, validation_seeds, explore_seed=env_seed(seed, REFINE_VALIDATE), **common) as validation,
    ):
        deadline = started + seconds if seconds is not None else math.inf
        state = Search(
            search, validation, policy.action_set, policy.n_actions, max_nodes, rng, deadline, max_trees, progress,
            offer_every,
        )  # fmt: skip
        given = shapes.from_policy(policy.simplify())
        state.start(given)
        search_before, before = state.s, state.v
        state.shrink_to(max_nodes)
        try:
            changed = True
            while changed:
                changed = False
                for name in moves:
                    while getattr(state, name)():
                        changed = True
        except OutOfBudget:
            pass
        if state.table is not None:  # the values no leaf takes any more (pruned since) are dropped
            state.adopt(state.table)
        refined = shapes.to_policy(state.shape, policy, dict(policy.metadata), state.action_set()).simplify()
    result = Refinement(
        policy=refined, before=before, after=state.v, search_before=search_before, search_after=state.s,
        nodes_before=policy.n_nodes, nodes_after=refined.n_nodes, moves=state.moves, trees_judged=state.judged,
        seconds=time.monotonic() - started, seed=seed, engine=search.engine, search_episodes=search_episodes,
        validation_episodes=validation_episodes, restart=restart,
    )  # fmt: skip
    return with_refine_record(result, policy)


def refine_restarts(
    policy: TreePolicy,
    env: gym.Env,
    *,
    restarts: int,
    workers: int | None = None,
    ray: str | None = None,
    **settings: Any,
) -> Refinement:
    """``restarts`` independent refinements of ``policy`` (restart k searches on episodes of its
    own; all confirm on the same validation episodes), the best on validation kept (ties: fewer
    nodes, then the earlier restart). They run in ``workers`` processes at once (None: one per
    core), each environment made again from ``env.spec``, or as Ray tasks (``ray``: an address,
    "auto" or "local"); an environment that cannot be made again (not from the registry, or wrapped)
    refines in this process, one restart after the other. ``settings``: those of :func:`refine`."""
    check_int("restarts", restarts, 1)
    if workers is not None:
        check_int("workers", workers, 1)
    settings.setdefault("seed", None)
    settings["seed"] = resolve_seed(check_seed(settings["seed"]))
    n = workers or os.cpu_count() or 1
    if restarts == 1 or (ray is None and (n == 1 or not remakeable(env))):
        results = [refine(policy, env, restart=k, **settings) for k in range(restarts)]
    else:
        settings["workers"] = 1  # one thread per restart: the restarts are the parallel part
        jobs = [(policy, env.spec, settings, k) for k in range(restarts)]
        results = run_jobs(refine_in_worker, jobs, n, ray)
    return max(results, key=lambda r: (r.after, -r.nodes_after, -r.restart))


def refine_in_worker(policy: TreePolicy, spec: Any, settings: dict[str, Any], restart: int) -> Refinement:
    """One restart of :func:`refine_restarts`, in a worker process."""
    if spec.id not in gym.registry:  # registered in the parent at run time
        gym.registry[spec.id] = spec
    env = gym.make(spec)
    try:
        return refine(policy, env, restart=restart, **settings)
    finally:
        env.close()


def episode_seeds(
    seed: int, restart: int, n_validation: int, n_search: int
) -> tuple[np.ndarray, np.ndarray, np.random.Generator]:
    """The validation episodes' seeds (the seed's own), the search episodes' (restart ``restart``'s,
    none of them a validation seed) and the search's generator."""
    validation = stream(seed, REFINE_VALIDATE).choice(2**31 - 1, size=n_validation, replace=False)
    rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed, spawn_key=(REFINE, restart))))
    taken = set(validation.tolist())
    search: list[int] = []
    while len(search) < n_search:
        for s in rng.choice(2**31 - 1, size=n_search, replace=False).tolist():
            if s not in taken and len(search) < n_search:
                taken.add(s)
                search.append(s)
    return validation, np.array(search, dtype=np.int64), rng


def with_refine_record(result: Refinement, given: TreePolicy) -> Refinement:
    """``result`` whose policy's metadata lists the refinement among its edits."""
    import dataclasses

    policy = result.policy.with_edit(dict(edit="refine", **result.record()), base=given.metadata)
    return dataclasses.replace(result, policy=policy)
