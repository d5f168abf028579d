"""The studio's editing session: the policy as loaded, the policies each edit made, undo and redo.

Every edit goes through the policy's own editing API (``TreePolicy.with_action``,
``with_threshold``, ``with_leaf``, ``simplify``), which validates it and returns a new policy
with the edit appended to ``metadata["edits"]``; the session only keeps the resulting policies in
order. Undo steps back to the previous policy, redo forward; a new edit after an undo drops the
undone ones (as in any editor). Node ids are those of the *current* policy: edits that remove
nodes (replace, simplify) renumber the rest, so ids are never kept across edits.

The history stays linear in its size: the policies it keeps carry no metadata (the editing API
copies a policy's whole metadata into each new one, so keeping it would cost every earlier edit
again at every step); each step keeps only the entries its edit added, and the download puts the
original's metadata and all those entries back together. At most ``max_history`` policies and
``max_history_nodes`` nodes in all are kept (the original always, so that undoing everything
still gives the policy as loaded); beyond that the oldest edits can no longer be undone one by
one, but they stay in the downloaded policy's list of edits.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from cqi.policy.tree_policy import TreePolicy

EDIT_KINDS = ("set_action", "set_threshold", "replace", "simplify")
MAX_HISTORY = 500  # policies kept for undo; older edits are still listed in the downloaded policy
MAX_HISTORY_NODES = 1_000_000  # nodes in all of them (about 70 bytes each): the cap for large trees


class EditRefused(ValueError):
    """An edit the policy (or the session) refuses; its message says why, for the page."""


@dataclass(frozen=True)
class Edit:
    """One edit asked for: ``kind`` (one of ``EDIT_KINDS``), the node it applies to (None for
    ``simplify``) and its value (an action index for ``set_action``/``replace``, a threshold
    for ``set_threshold``)."""

    kind: str
    node: int | None = None
    value: Any = None


def describe_edit(entry: Mapping[str, Any]) -> str:
    """One line saying what an entry of ``metadata["edits"]`` changed (node ids as they were
    before that edit)."""
    kind = entry.get("edit")
    try:
        if kind == "set_action":
            return f"leaf {entry['node']}: action {entry['old']} \u2192 {entry['new']}"
        if kind == "set_threshold":
            return (
                f"branch {entry['node']}: {entry['feature']} < {float(entry['old']):.6g} "
                f"\u2192 {entry['feature']} < {float(entry['new']):.6g}"
            )
        if kind == "replace":
            size = entry["removed_nodes"]
            return f"node {entry['node']}: subtree of {size} nodes \u2192 one leaf, action {entry['new']}"
        if kind == "simplify":
            return f"simplified: {entry['nodes_before']} \u2192 {entry['nodes_after']} nodes (same action everywhere)"
    except (KeyError, TypeError, ValueError):
        pass
    return str(dict(entry))


def edits_of(policy: TreePolicy) -> list[Any]:
    edits = policy.metadata.get("edits")
    return list(edits) if isinstance(edits, list) else []


@dataclass
class Step:
    """One policy of the history: what made it (``label``, and the ``metadata["edits"]``
    entries its edit added) and the tree itself, without metadata."""

    label: str
    policy: TreePolicy
    entries: list[Any] = field(default_factory=list)


def bare(policy: TreePolicy) -> TreePolicy:
    """A copy of ``policy`` without metadata, sharing its (read-only) arrays: the session's
    own copy of the loaded tree, built without validating it again."""
    out = copy.copy(policy)
    out.metadata = {}
    out.feature_names, out.action_names = list(policy.feature_names), list(policy.action_names)
    out.seed_exploration(None)  # (its own exploration draws, not the original's generator)
    return out


class StudioSession:
    """The policies of one editing session: ``original`` (as loaded) and one per edit.

    ``current`` is the policy the page shows and edits (without metadata: :meth:`download` gives
    it with its provenance and edits); ``revision`` counts every change of it (edit, undo, redo),
    so that the page can say which tree its node ids refer to.
    """

    def __init__(
        self,
        policy: TreePolicy,
        source_name: str = "policy.json",
        max_history: int = MAX_HISTORY,
        max_history_nodes: int = MAX_HISTORY_NODES,
    ) -> None:
        self.original = policy
        self.source_name = source_name
        self.max_history = max(2, max_history)
        self.max_history_nodes = max_history_nodes
        self.steps: list[Step] = [Step(f"loaded {source_name}", bare(policy))]
        self.cursor = 0
        self.revision = 0
        self.dropped = 0  # edits dropped from the front of the history (beyond the caps)
        self.dropped_entries: list[Any] = []  # their metadata["edits"] entries, for the download
        self.nodes = policy.n_nodes  # in all the steps' policies

    @property
    def current(self) -> TreePolicy:
        return self.steps[self.cursor].policy

    @property
    def can_undo(self) -> bool:
        return self.cursor > 0

    @property
    def can_redo(self) -> bool:
        return self.cursor < len(self.steps) - 1

    def apply(self, edit: Edit) -> str:
        """Make ``edit`` on the current policy through its editing API; returns the line that
        describes it. Raises :class:`EditRefused` (a ``ValueError``) with the reason."""
        try:
            new = self._edited(self.current, edit)
        except EditRefused:
            raise
        except ValueError as e:  # the policy's own refusal (bad node, action, threshold, ...)
            raise EditRefused(str(e)) from None
        entries = edits_of(new)  # (the current policy has no edits of its own: only this edit's)
        new.metadata = {}  # (the session's own policy: its edits are kept in the step)
        label = "; ".join(describe_edit(e) for e in entries if isinstance(e, Mapping)) or edit.kind
        for undone in self.steps[self.cursor + 1 :]:
            self.nodes -= undone.policy.n_nodes
        del self.steps[self.cursor + 1 :]
        self.steps.append(Step(label, new, entries))
        self.nodes += new.n_nodes
        while len(self.steps) > 2 and (len(self.steps) > self.max_history or self.nodes > self.max_history_nodes):
            oldest = self.steps.pop(1)
            self.nodes -= oldest.policy.n_nodes
            self.dropped_entries += oldest.entries
            self.dropped += 1
        self.cursor = len(self.steps) - 1
        self.revision += 1
        return label

    @staticmethod
    def _edited(policy: TreePolicy, edit: Edit) -> TreePolicy:
        if edit.kind == "simplify":
            new = policy.simplify()
            if new == policy:
                raise EditRefused(
                    "nothing to simplify: no neighbouring leaves take the same action and every branch side "
                    "can be reached, so the tree is already as small as it can be"
                )
            return new
        if edit.kind not in EDIT_KINDS or edit.node is None:
            raise EditRefused(f"unknown edit {edit.kind!r}; give one of {', '.join(EDIT_KINDS)}")
        if edit.kind == "set_action":
            leaf = policy.node_id(edit.node, kind="leaf")
            action = policy.action_index(edit.value)
            if action == policy.action[leaf]:
                raise EditRefused(f"leaf {leaf} already takes action {policy.action_names[action]}; pick another")
            return policy.with_action(leaf, action)
        if edit.kind == "set_threshold":
            branch = policy.node_id(edit.node, kind="branch")
            if isinstance(edit.value, (int, float)) and float(edit.value) == policy.threshold[branch]:
                raise EditRefused(f"branch {branch} already tests at {float(edit.value):.6g}; give another threshold")
            return policy.with_threshold(branch, edit.value)
        return policy.with_leaf(edit.node, edit.value)

    def undo(self) -> str:
        """Back to the policy before the last edit; returns what was undone."""
        if not self.can_undo:
            raise EditRefused("nothing to undo: this is the policy as loaded")
        label = self.steps[self.cursor].label
        self.cursor -= 1
        self.revision += 1
        return label

    def redo(self) -> str:
        """Forward to the policy of the next undone edit; returns what was redone."""
        if not self.can_redo:
            raise EditRefused("nothing to redo: no edit has been undone since the last edit")
        self.cursor += 1
        self.revision += 1
        return self.steps[self.cursor].label

    def history(self) -> list[dict[str, Any]]:
        """The listed history: one entry per policy, the current one marked, undone ones too."""
        return [
            {
                "index": i,
                "text": step.label,
                "n_nodes": step.policy.n_nodes,
                "current": i == self.cursor,
                "undone": i > self.cursor,
            }
            for i, step in enumerate(self.steps)
        ]

    def edits(self) -> list[Any]:
        """``metadata["edits"]`` of the current policy: the original's, then every edit made up
        to the current one (those no longer undoable included: every step after the original
        was made on top of them; back at the original, none)."""
        if self.cursor == 0:
            return edits_of(self.original)
        made = [entry for step in self.steps[1 : self.cursor + 1] for entry in step.entries]
        return [*edits_of(self.original), *self.dropped_entries, *made]

    def download(self) -> TreePolicy:
        """The current policy as it is saved: its metadata is the original's provenance with
        the edits appended, plus ``metadata["studio"]`` naming the file it was edited from."""
        metadata = copy.deepcopy(self.original.metadata)
        edits = copy.deepcopy(self.edits())
        if edits:
            metadata["edits"] = edits
        metadata["studio"] = {"edited_from": self.source_name, "edits": len(edits)}
        out = bare(self.current)  # (the same valid tree: nothing to check again)
        out.metadata = metadata
        return out
