"""``cqi show`` and ``cqi edit``: read, picture and change a saved policy from the command line.

Registered on the ``cqi`` command by ``add_commands``. Mistakes (bad node ids, actions,
thresholds, flags, files) raise ``UsageError``, ``ValueError`` or ``PolicyFormatError``, which
``cqi.cli.main`` prints as one line on stderr with exit code 2.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from cqi.cli.basics import UsageError, at_least, output_file
from cqi.envs.making import EnvChoice, choose_env, recorded_env
from cqi.files import save_figure, write_bytes, write_text
from cqi.policy.io import load_policy, save_policy
from cqi.policy.tree_policy import TreePolicy

TEXT_FORMATS = ("text", "dot", "python")
PICTURE_SUFFIXES = (".png", ".svg", ".pdf")
PICTURE_FORMATS = ("png", "partition", "map")

SHOW_EXAMPLES = """\
formats:
  text       indented text (scikit-learn export_text style), to stdout or --out
  dot        Graphviz DOT source; with --render, drawn by Graphviz to --out (.png, .svg, .pdf)
  python     a plain Python function policy(obs) -> int, exactly equal to the policy
  png        the tree as a picture drawn with matplotlib (no Graphviz needed); --out required
  partition  the regions of two features (--features), the others fixed (--fixed NAME=VALUE),
             coloured by action; --bounds or --env give the axes' ranges. For a cartesian
             RobotNav policy with --features x y, the goal and hole are drawn.
  map        RobotNav only: the action in every position of the world, from the observation the
             environment gives there (polar or cartesian, read from the policy's feature names,
             or from --env); --hole X Y places the hole (default 4.5 4.5)

examples:
  cqi show run/policy.json --show-ids --show-visits
  cqi show run/policy.json --format python --out policy_fn.py
  cqi show run/policy.json --format png --out tree.png
  cqi show run/policy.json --format map --out action_map.png
  cqi show runB/policy.json --format partition --features x y \\
      --fixed hole_x=4.5 --fixed hole_y=4.5 --fixed past_hole=0 --out partition.png
"""

EDIT_EXAMPLES = """\
Node ids are those of POLICY.json, as `cqi show POLICY.json --show-ids` prints them. All edits
apply at once (so ids never shift between them), then --simplify. Actions are names or indices.
The result is a policy file like any other: `cqi eval NEW.json --env ...` evaluates it.

examples:
  cqi edit run/policy.json --set-action 12=left --out edited.json
  cqi edit run/policy.json --replace 1=toward --out edited.json
  cqi edit run/policy.json --set-threshold 0=3.0 --simplify --out edited.json
"""


def add_commands(subparsers: Any) -> None:
    """Register ``show`` and ``edit`` on the ``cqi`` command's subparsers."""
    show = subparsers.add_parser(
        "show",
        help="print or picture a saved policy (text, DOT, Python, PNG, partition, action map)",
        description="Print or draw a saved policy.",
        epilog=SHOW_EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    show.add_argument("policy_file", metavar="POLICY.json", help="policy file (JSON)")
    show.add_argument("--format", choices=TEXT_FORMATS + PICTURE_FORMATS, default="text", help="default: text")
    show.add_argument("--out", metavar="FILE", help="output file (text formats: default stdout; pictures: required)")
    show.add_argument("--show-q", action="store_true", help="show each leaf's Q values")
    show.add_argument("--show-visits", action="store_true", help="show visit frequencies")
    show.add_argument("--show-ids", action="store_true", help="show node ids (the ids cqi edit takes)")
    show.add_argument("--decimals", type=at_least(0), default=3, help="decimals of numbers in labels (default: 3)")
    show.add_argument("--render", action="store_true", help="with --format dot: draw with Graphviz to --out")
    show.add_argument("--function-name", default="policy", help="with --format python (default: policy)")
    region = show.add_argument_group("partition and map")
    region.add_argument(
        "--features", nargs=2, metavar=("X", "Y"), help="partition: the two features (names or indices)"
    )
    region.add_argument(
        "--fixed", action="append", default=[], metavar="NAME=VALUE", help="partition: another feature's value"
    )
    region.add_argument(
        "--bounds", nargs=4, type=float, metavar=("XLO", "XHI", "YLO", "YHI"), help="partition: ranges of the axes"
    )
    region.add_argument(
        "--env",
        help="Gymnasium id: partition ranges from its observation space; map: its observation "
        "(default: the environment the policy records)",
    )
    region.add_argument("--hole", nargs=2, type=float, metavar=("X", "Y"), help="map: the hole's centre")
    region.add_argument("--resolution", type=at_least(2), default=200, help="map: cells per side (default: 200)")
    region.add_argument("--dpi", type=at_least(10), default=120, help="pictures: dots per inch (default: 120)")
    show.set_defaults(run=cmd_show)

    edit = subparsers.add_parser(
        "edit",
        help="change a saved policy: leaf actions, thresholds, subtrees; simplify",
        description="Change a saved policy and save the result; prints every change and the node counts.",
        epilog=EDIT_EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    edit.add_argument("policy_file", metavar="POLICY.json", help="policy file (JSON)")
    edit.add_argument(
        "--set-action", action="append", default=[], metavar="NODE=ACTION", help="give leaf NODE another action"
    )
    edit.add_argument(
        "--set-threshold", action="append", default=[], metavar="NODE=VALUE", help="move branch NODE's threshold"
    )
    edit.add_argument(
        "--replace", action="append", default=[], metavar="NODE=ACTION", help="replace NODE's subtree by one leaf"
    )
    edit.add_argument("--simplify", action="store_true", help="then simplify (same action in every state)")
    edit.add_argument("--out", required=True, metavar="NEW.json", help="where to write the edited policy")
    edit.set_defaults(run=cmd_edit)


# -- show -------------------------------------------------------------------------------------
def cmd_show(args: argparse.Namespace) -> int:
    if args.render and args.format != "dot":
        raise UsageError("--render goes with --format dot (--format png draws the tree without Graphviz)")
    picture_wanted = args.format in PICTURE_FORMATS or args.render
    if picture_wanted and args.out is None:
        raise UsageError(f"--format {args.format} draws a picture: give --out FILE (.png, .svg or .pdf)")
    out = None
    if args.out is not None:
        out = output_file("--out", args.out, PICTURE_SUFFIXES if picture_wanted else ())
    policy = load_policy(args.policy_file)
    labels = dict(show_q=args.show_q, show_visits=args.show_visits, decimals=args.decimals, show_ids=args.show_ids)
    if picture_wanted:
        if args.render:
            render_dot(policy, out, labels)
        else:
            save_figure(picture(policy, args, labels), out, dpi=args.dpi)
        print(f"wrote {out}")
        return 0
    if args.format == "text":
        text = policy.to_text(**labels)
    elif args.format == "dot":
        text = policy.to_dot(**labels)
    else:
        text = policy.to_python(args.function_name)
    if out is None:
        print(text, end="")
    else:
        write_text(out, text)
        print(f"wrote {out}")
    return 0


def render_dot(policy: TreePolicy, out: Path, labels: dict[str, Any]) -> None:
    """Draw ``to_dot`` with Graphviz into ``out`` (format from its suffix); nothing but ``out``
    is written, and only once Graphviz has drawn it."""
    try:
        source = policy.draw(**labels)
    except ImportError as e:
        raise UsageError(str(e)) from None
    import graphviz

    try:
        data = source.pipe(format=out.suffix.lstrip(".").lower())
    except graphviz.ExecutableNotFound:
        raise UsageError(
            "Graphviz's dot program is not installed (https://graphviz.org/download/); "
            "--format png draws the tree with matplotlib instead"
        ) from None
    except (graphviz.CalledProcessError, ValueError) as e:
        raise UsageError(f"Graphviz could not draw {out}: {str(e).splitlines()[0] if str(e) else e}") from None
    write_bytes(out, data)


def picture(policy: TreePolicy, args: argparse.Namespace, labels: dict[str, Any]) -> Any:
    """The matplotlib figure of ``--format png|partition|map``."""
    from cqi import plots

    if args.format == "png":
        return plots.plot_tree(policy, **labels)
    if args.format == "partition":
        return partition_figure(policy, args)
    return action_map_figure(policy, args)


def partition_figure(policy: TreePolicy, args: argparse.Namespace) -> Any:
    """``--format partition``: ``--features X Y``, every other feature given by ``--fixed``."""
    from cqi import plots

    features = [feature_arg(policy, f) for f in (args.features or (0, 1))]
    fixed = dict(assignment(text, "--fixed", "NAME=VALUE", "hole_x=4.5") for text in args.fixed)
    fixed = {feature_arg(policy, name): number_arg(value, "--fixed", name) for name, value in fixed.items()}
    given = {plots.feature_index(policy, f) for f in [*features, *fixed]}
    missing = [name for i, name in enumerate(policy.feature_names) if i not in given]
    if missing:
        example = " ".join(f"--fixed {name}=VALUE" for name in missing)
        raise UsageError(f"give a value to every feature not plotted: missing {', '.join(missing)} ({example})")
    bounds = None
    if args.bounds is not None:
        bounds = (args.bounds[:2], args.bounds[2:])
    elif args.env is not None or recorded_env(policy.metadata) is not None:
        bounds = space_bounds(choose_env(args.env, policy.metadata), policy, features)
    return plots.plot_partition(policy, features, fixed=fixed, bounds=bounds, show_ids=True)


def action_map_figure(policy: TreePolicy, args: argparse.Namespace) -> Any:
    """``--format map``: the observation kind from ``--env`` or the policy's recorded environment,
    else from the feature names; the hole from ``--hole``, else the environment's fixed hole,
    else (4.5, 4.5)."""
    from cqi import plots

    polar = past_flag = None
    hole = tuple(args.hole) if args.hole is not None else None
    if args.env is not None or recorded_env(policy.metadata) is not None:
        choice = choose_env(args.env, policy.metadata)
        env = choice.make().unwrapped
        if not hasattr(env, "polar") or not hasattr(env, "past_obstacle_flag"):
            raise UsageError(f"--format map draws RobotNav's world; {choice.id} ({choice.source}) is not RobotNav")
        polar, past_flag = env.polar, env.past_obstacle_flag
        if hole is None and not env.random_hole:
            env.reset(seed=0)
            hole = tuple(env.hole_pos)
    elif not plots.tree.is_robotnav_features(policy.feature_names):
        raise UsageError(
            f"--format map draws RobotNav's world; the policy's features {policy.feature_names} are not RobotNav's "
            "and it records no environment (give --env cqi/RobotNav...)"
        )
    kwargs = {} if hole is None else {"hole": hole}
    return plots.plot_action_map(policy, polar=polar, past_flag=past_flag, resolution=args.resolution, **kwargs)


def space_bounds(choice: EnvChoice, policy: TreePolicy, features: list[int | str]) -> tuple[tuple[float, float], ...]:
    """The observation space's low and high of the two features, which must be finite."""
    from cqi import plots

    space = choice.make().observation_space
    env_id = choice.id
    if getattr(space, "shape", None) != (policy.n_features,):
        raise UsageError(
            f"{env_id}'s observation space {space} does not fit this policy's {policy.n_features} features"
        )
    out = []
    for f in features:
        i = plots.feature_index(policy, f)
        lo, hi = float(space.low[i]), float(space.high[i])
        if not (abs(lo) < 1e30 and abs(hi) < 1e30):
            raise UsageError(f"{env_id} does not bound {policy.feature_names[i]} ({lo:g}..{hi:g}); give --bounds")
        out.append((lo, hi))
    return tuple(out)


def feature_arg(policy: TreePolicy, text: int | str) -> int | str:
    """A feature given on the command line: its name, or else its index."""
    if isinstance(text, int) or text in policy.feature_names:
        return text
    try:
        return int(text)
    except ValueError:
        raise UsageError(f"feature {text!r} is not one of this policy's: {', '.join(policy.feature_names)}") from None


# -- edit -------------------------------------------------------------------------------------
def cmd_edit(args: argparse.Namespace) -> int:
    if not (args.set_action or args.set_threshold or args.replace or args.simplify):
        raise UsageError("nothing to do: give --set-action, --set-threshold, --replace and/or --simplify")
    out = output_file("--out", args.out, (".json",))
    policy = load_policy(args.policy_file)
    actions = node_map(args.set_action, "--set-action", "NODE=ACTION", "12=left", lambda v: action_arg(policy, v))
    thresholds = node_map(args.set_threshold, "--set-threshold", "NODE=VALUE", "0=3.0", number_arg)
    leaves = node_map(args.replace, "--replace", "NODE=ACTION", "1=toward", lambda v: action_arg(policy, v))
    edited = policy
    if actions or thresholds or leaves:
        edited = policy.edited(actions=actions, thresholds=thresholds, leaves=leaves)
    if args.simplify:
        edited = edited.simplify()
    save_policy(edited, out)
    done = len(policy.metadata.get("edits", [])) if isinstance(policy.metadata.get("edits"), list) else 0
    for entry in edited.metadata["edits"][done:]:
        print(describe_edit(entry))
    print(f"{policy.n_nodes} nodes before, {edited.n_nodes} after; wrote {out}")
    return 0


def assignment(text: str, flag: str, form: str, example: str) -> tuple[str, str]:
    key, sep, value = text.partition("=")
    if not sep or not key.strip() or not value.strip():
        raise UsageError(f"{flag} takes {form} (for example {flag} {example}), got {text!r}")
    return key.strip(), value.strip()


def node_map(texts: list[str], flag: str, form: str, example: str, parse: Any) -> dict[int, Any]:
    """``NODE=VALUE`` flags as ``{node: parse(VALUE)}``; a node given twice is a mistake."""
    out: dict[int, Any] = {}
    for text in texts:
        key, value = assignment(text, flag, form, example)
        try:
            node = int(key)
        except ValueError:
            raise UsageError(
                f"{flag} takes {form} with an integer node id (for example {example}), got {text!r}"
            ) from None
        if node in out:
            raise UsageError(f"node {node} is given twice to {flag}; give each node once")
        out[node] = parse(value)
    return out


def action_arg(policy: TreePolicy, text: str) -> int | str:
    """An action given on the command line: its name, or else its index (the policy checks it)."""
    if text in policy.action_names:
        return text
    try:
        return int(text)
    except ValueError:
        return text


def number_arg(text: str, flag: str = "--set-threshold", name: str = "") -> float:
    try:
        return float(text)
    except ValueError:
        raise UsageError(f"{flag}: {name + ' ' if name else ''}value must be a number, got {text!r}") from None


def describe_edit(entry: dict[str, Any]) -> str:
    """One line saying what an entry of ``metadata["edits"]`` changed."""
    kind = entry.get("edit")
    if kind == "set_action":
        return f"node {entry['node']}: action {entry['old']} -> {entry['new']}"
    if kind == "set_threshold":
        return f"node {entry['node']}: threshold on {entry['feature']} {entry['old']:.6g} -> {entry['new']:.6g}"
    if kind == "replace":
        size = entry["removed_nodes"]
        return f"node {entry['node']}: subtree of {size} nodes replaced by a leaf with action {entry['new']}"
    if kind == "simplify":
        return f"simplified: {entry['nodes_before']} -> {entry['nodes_after']} nodes (same action in every state)"
    return str(entry)
