"""Markdown tables of the committed benchmark JSON (``benchmarks/results/``), for
docs/performance.md: each number in those tables comes from one file, with its command,
machine and date beside it.

    python benchmarks/tables.py [--results benchmarks/results] [--write]

prints every generated block of docs/performance.md, each between its
``<!-- tables: NAME -->`` and ``<!-- end of tables: NAME -->`` markers; ``--write`` puts them
into the document in place. A test checks that the document holds what this script makes.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

RESULTS = Path(__file__).parent / "results"
DOCUMENT = Path(__file__).parents[1] / "docs" / "performance.md"
PHASES = ("rollout", "advantages", "actors", "critics", "update", "iteration")
# the overlapped iteration's phases (phases.py), where the measurement has them
OVERLAPPED_PHASES = ("shuffles", "sides_overlapped", "iteration_overlapped")


def _source(data: dict, name: str) -> str:
    return f"`{name}`: `{data['command']}`, {data['machine']}, {data['date']}."


def peer_table(before: dict, after: dict, names: tuple[str, str]) -> str:
    """Median env steps/s and first compile per variant, before and after, each against the
    peer's medians measured in the same session."""
    lines = [
        "| run | steps/s before | × peer | steps/s after | × peer | compile before (s) "
        "| × peer | compile after (s) | × peer |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    # the peer's run with fewer epochs only splits its phases (the phases table)
    variants = [v for v in after["medians"] if not v.endswith("-epochs")]
    for variant in variants:
        a = after["medians"][variant]
        b = before["medians"].get(variant)
        old = (
            [f"{b['env_steps_per_second']:,.0f}", f"{b['rate_vs_peer']:.2f}"]
            + [f"{b['compile_seconds']:.1f}", f"{b['compile_vs_peer']:.2f}"]
            if b is not None
            else ["–"] * 4
        )
        lines.append(
            f"| {variant} | {old[0]} | {old[1]} "
            f"| {a['env_steps_per_second']:,.0f} | {a['rate_vs_peer']:.2f} "
            f"| {old[2]} | {old[3]} "
            f"| {a['compile_seconds']:.1f} | {a['compile_vs_peer']:.2f} |"
        )
    runs = {v: after["medians"][v]["runs"] for v in after["medians"]}
    lines.append("")
    lines.append(f"Medians of {min(runs.values())}–{max(runs.values())} runs per row.")
    if any(v.endswith("@baseline") for v in variants):
        lines.append(
            "`@baseline`: the older lvmarl source given to `--baseline-src`, run in the same turns."
        )
    lines.append(f"Before: {_source(before, names[0])} After: {_source(after, names[1])}")
    return "\n".join(lines)


def phases_table(before: dict, after: dict, peer: dict, names: tuple[str, str, str]) -> str:
    """Milliseconds per iteration (2,048 env steps) of each phase, before and after, and the
    peer's rollout-and-GAE and update from its runs with and without update epochs."""
    head = "| phase | " + " | ".join(
        f"{row['variant']} before | {row['variant']} after" for row in after["phases"]
    )
    lines = [head + " | JaxMARL IPPO |", "|---" * (1 + 2 * len(after["phases"]) + 1) + "|"]
    by_variant = {row["variant"]: row for row in before["phases"]}
    medians = peer["medians"]
    steps = after["phases"][0]["env_steps_per_iteration"]
    peer_ms = {}
    if "jaxmarl-ippo" in medians and "jaxmarl-ippo-1-epochs" in medians:
        # its yaml's epochs against one epoch: the difference is the other epochs' time
        epochs = peer["peer_epochs"]
        total = 1000 * steps / medians["jaxmarl-ippo"]["env_steps_per_second"]
        one = 1000 * steps / medians["jaxmarl-ippo-1-epochs"]["env_steps_per_second"]
        per_epoch = (total - one) / (epochs - 1)
        peer_ms = {
            "rollout": f"{one - per_epoch:.1f} (with GAE)",
            "update": f"{epochs * per_epoch:.1f}",
            "iteration": f"{total:.1f}",
        }
    overlapped = [p for p in OVERLAPPED_PHASES if f"{p}_ms" in after["phases"][0]]
    for phase in PHASES + tuple(overlapped):
        cells = []
        for row in after["phases"]:
            old = by_variant.get(row["variant"], {}).get(f"{phase}_ms")
            cells.append(f"{old:.1f}" if old is not None else "–")
            cells.append(f"{row[f'{phase}_ms']:.1f}")
        label = phase.replace("_overlapped", ", overlapped")
        lines.append(f"| {label} | " + " | ".join(cells) + f" | {peer_ms.get(phase, '–')} |")
    lines.append("")
    lines.append(f"Before: {_source(before, names[0])} After: {_source(after, names[1])}")
    lines.append(f"JaxMARL: {_source(peer, names[2])}")
    return "\n".join(lines)


def throughput_table(before: dict, after: dict, names: tuple[str, str]) -> str:
    """``throughput.py`` rows of the same algorithm and setting, before and after."""
    lines = [
        "| algo | setting | steps/s before | steps/s after | after / before |",
        "|---|---|---|---|---|",
    ]
    old = {(r["algo"], r["setting"]): r for r in before["results"] if "error" not in r}
    for row in after["results"]:
        match = old.get((row["algo"], row["setting"]))
        if "error" in row or match is None:
            continue
        b, a = match["env_steps_per_second"], row["env_steps_per_second"]
        lines.append(f"| {row['algo']} | {row['setting']} | {b:,.0f} | {a:,.0f} | {a / b:.2f} |")
    lines.append("")
    for label, data, name in (("Before", before, names[0]), ("After", after, names[1])):
        lines.append(f"{label}: `{name}`, {data['command']}, {data['date']}.")
    return "\n".join(lines)


LEVER_PAIRS = {
    "agents_vmapped": "the update, every agent's actor step vmapped over the agents",
    "critic_values": "the advantages, the critics' values vmapped over the critics",
    "eigen_threads": "48 actor steps, XLA's Eigen single-threaded",
}
COMPILE_PAIRS = {
    "compile_split": "the chunk program's first compile, one LLVM module or 32",
    "compile_llvm_level": "the chunk program's first compile, LLVM level 1 or 3",
}


def levers_table(levers: dict, name: str) -> str:
    """``levers.py``'s pairs: each side's median, whether the two compute the same bits, and
    the actor step's cost by minibatch size."""
    lines = ["| measured | A | B | bit-identical |", "|---|---|---|---|"]
    for key, label in LEVER_PAIRS.items():
        (a, ta), (b, tb) = levers[key]["timings"].items()
        lines.append(
            f"| {label} | {a}: {ta['median_ms']:.2f} ms | {b}: {tb['median_ms']:.2f} ms "
            f"| {'yes' if levers[key]['bit_identical'] else 'no'} |"
        )
    for key, label in COMPILE_PAIRS.items():
        pair = levers[key]
        (a, sa), (b, sb) = pair["median_seconds"].items()
        cpu = pair["median_processor_seconds"]
        lines.append(
            f"| {label} | {a}: {sa:.1f} s ({cpu[a]:.1f} s of processor) "
            f"| {b}: {sb:.1f} s ({cpu[b]:.1f} s of processor) "
            f"| {'yes' if pair['bit_identical'] else 'no'} |"
        )
    if "noise_draws" in levers:
        pair = levers["noise_draws"]
        (a, sa), (b, sb) = pair["median_seconds"].items()
        lines.append(
            f"| the compile of a rollout's action-noise draws | {a}: {sa:.2f} s | {b}: {sb:.2f} s "
            f"| {'yes' if pair['bit_identical'] else 'no'} |"
        )
    steps = "; ".join(f"{k}: {v['us_per_step']:.0f} µs" for k, v in levers["actor_step"].items())
    lines += ["", f"One actor step (forward, backward, Adam, diagnostics): {steps}.", ""]
    lines.append(f"{_source(levers, name)}")
    return "\n".join(lines)


def _cite(data: dict, name: str) -> str:
    """Where a table's numbers come from: its file, command, machine and date."""
    machine = data["machine"]
    if isinstance(machine, dict):  # throughput.py's own description of the machine
        machine = f"{machine.get('cpus', '?')} cores"
    return f"`benchmarks/results/{name}`: `{data['command']}`, {machine}, {data['date']}."


def drift_table(peer: dict, name: str) -> str:
    """The same program's runs within one session: the spread of each variant's rate."""
    lines = ["| variant | runs | env steps/s, slowest | fastest | fastest / slowest |"]
    lines.append("|---|---|---|---|---|")
    by_variant: dict[str, list[float]] = {}
    for run in peer["runs"]:
        if "error" not in run:
            by_variant.setdefault(run["variant"], []).append(run["env_steps_per_second"])
    for variant, rates in by_variant.items():
        lo, hi = min(rates), max(rates)
        lines.append(f"| {variant} | {len(rates)} | {lo:,.0f} | {hi:,.0f} | {hi / lo:.2f} |")
    lines += ["", _cite(peer, name)]
    return "\n".join(lines)


def _returns(values: list | None) -> str:
    if not values:
        return "–"
    return ", ".join(f"{v:.1f}" for v in values)


def main_job_table(data: dict, name: str) -> str:
    """``main_job.py``: each run of ``lvmarl train`` as a user runs it."""
    lines = [
        "| run | process (s) | compile (s) | loop env steps/s | process env steps/s "
        "| peak RSS so far (MB) | first eval return | last eval return |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for index, run in enumerate(data["runs"], 1):
        if "error" in run:
            lines.append(f"| {index} | failed: {' '.join(run['error'])} |||||||")
            continue
        lines.append(
            f"| {index} | {run['process_seconds']:.1f} | {run['compile_seconds']:.1f} "
            f"| {run['loop_env_steps_per_second']:,.0f} "
            f"| {run['process_env_steps_per_second']:,.0f} | {run['peak_rss_mb_so_far']:,.0f} "
            f"| {_returns(run['initial_eval_return'])} | {_returns(run['final_eval_return'])} |"
        )
    same = "byte-identical" if data["metrics_identical"] else "not identical"
    keys = " ".join(data["keys"]) or "no keys: the main job"
    lines += ["", f"`lvmarl train` ({keys}); the runs' metrics.csv files: {same}."]
    lines.append(_cite(data, name))
    return "\n".join(lines)


def side_by_side_table(data: dict, name: str) -> str:
    """``throughput.py --side-by-side``: every entry's chunks timed in turns in one process."""
    lines = [
        "| algo | setting | seeds | env steps/s (median) | best chunk | compile (s) |",
        "|---|---|---|---|---|---|",
    ]
    for row in data["results"]:
        if "error" in row:
            lines.append(f"| {row['algo']} | {row['setting']} | failed |||||")
            continue
        lines.append(
            f"| {row['algo']} | {row['setting']} | {row['seeds']} "
            f"| {row['env_steps_per_second']:,.0f} | {row['best_env_steps_per_second']:,.0f} "
            f"| {row['compile_seconds']:.1f} |"
        )
    first = data["results"][0]
    lines += [
        "",
        f"Each rate: the median of {first['repeats']} chunks of {first['iterations_timed']} "
        "iterations, every entry's chunks in turns; env steps of all seeds together. Compile: "
        "building the training backend as `lvmarl train` does (its programs, the states and "
        "the evaluation's program).",
        _cite(data, name),
    ]
    return "\n".join(lines)


TRPO_ROWS = (
    ("the whole step, 10 CG iterations", "step_ms"),
    ("one CG iteration (a Gauss-Newton product and CG's vector work)", "per_cg_iteration_ms"),
    ("one damped Gauss-Newton product alone", "product_ms"),
    ("everything outside CG (gradient, linearization, line search, metrics)", "outside_cg_ms"),
    ("the actor's forward pass", "forward_ms"),
    ("its forward and backward passes", "forward_backward_ms"),
    ("the four bare products of the 128×128 layer that one product needs", "product_dots_bound_ms"),
)


def trpo_table(data: dict, name: str) -> str:
    """``trpo_step.py``: one agent's TRPO step and its parts, ms and in forward passes."""
    forward = data["forward_ms"]
    lines = ["| part | ms | forward passes |", "|---|---|---|"]
    for label, key in TRPO_ROWS:
        lines.append(f"| {label} | {data[key]:.2f} | {data[key] / forward:.1f} |")
    dots = data["dots_ms"]
    shapes = data["shapes"]
    lines += [
        "",
        f"Bare products: [B, H]·[H, H] (the forward layout) {dots['forward']:.2f} ms, "
        f"[B, H]ᵀ·[B, H] (a weight gradient) {dots['weight_gradient']:.2f} ms; "
        f"{shapes['samples']:,} samples, observation {shapes['obs']}, "
        f"hidden {'×'.join(map(str, shapes['hidden']))}.",
        _cite(data, name),
    ]
    return "\n".join(lines)


def _seconds(value: float | None) -> str:
    return "–" if value is None else f"{value:.3f}"


def scaling_table(files: list[tuple[str, dict]]) -> str:
    """``scaling.py``: each task's iteration split into its parts, its compile and its second
    start, seconds; one row per task of every file given."""
    lines = [
        "| task | setting | N | obs | rollout | values, GAE | actors | critic "
        "| actor per agent (bound) | compile | second start |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    sources = []
    for name, data in files:
        for row in data["results"]:
            if "error" in row:
                lines.append(f"| {row['task']} | failed: {' '.join(row['error'])} ||||||||||")
                continue
            bound = row.get("roofline_actor_per_agent_s")
            per_agent = _seconds(row["actor_per_agent_s"])
            if bound and not row["recurrent"]:
                per_agent += f" ({bound:.3f})"
            setting = row["setting"].replace("mpe_paper", "MPE setting")
            if row["recurrent"]:
                setting += ", GRU"
            second = row.get("second_start_seconds")
            lines.append(
                f"| {row['task']} | {setting} | {row['agents']} | {row['obs_dim']} "
                f"| {_seconds(row['rollout_s'])} | {_seconds(row['values_gae_s'])} "
                f"| {_seconds(row['actors_s'])} | {_seconds(row['critic_s'])} | {per_agent} "
                f"| {row['compile_seconds']:.1f} | {'–' if second is None else f'{second:.2f}'} |"
            )
        slope = data["summary"]["actor_ms_per_agent_slope"]
        fitted = "" if slope is None else f" Actors' time against N, fitted slope: {slope} ms."
        sources.append(_cite(data, name) + fitted)
    lines += [""] + sources
    return "\n".join(lines)


def host_table(data: dict, name: str) -> str:
    """``host_throughput.py``: a host task's stepping rate alone and in training, by workers."""
    lines = [
        "| env_workers | random actions, env steps/s | training, env steps/s "
        "| update (s) | stepping (s) | policy calls (s) | compile (s) | peak RSS (MB) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for row in data["results"]:
        if "error" in row:
            lines.append(f"| {row['workers']} | failed |||||||")
            continue
        split = row["seconds_per_iteration"]
        lines.append(
            f"| {row['workers']} | {row['random_steps_per_second']:,.0f} "
            f"| {row['train_steps_per_second']:,.0f} | {split['update']:.2f} "
            f"| {split['env_step']:.2f} | {split['policy']:.2f} "
            f"| {row['compile_seconds']:.1f} | {row['peak_rss_mb']:,.0f} |"
        )
    first = next(r for r in data["results"] if "error" not in r)
    lines += [
        "",
        f"`{data['env']}`, {data['algo']} at its preset: {first['n_envs']} envs × "
        f"{first['rollout_len']} steps, {first['ppo_epochs']} epochs, "
        f"{'×'.join(map(str, first['hidden']))}; seconds per iteration.",
        _cite(data, name),
    ]
    return "\n".join(lines)


def overlap_table(data: dict, name: str) -> str:
    """``throughput.py --side-by-side`` at ``paper_overlapped`` (overlap=true) and
    ``paper_one_program`` (overlap=false): each algorithm's two rates and their ratio."""
    rates: dict[str, dict[str, dict]] = {}
    for row in data["results"]:
        if "error" not in row:
            rates.setdefault(row["algo"], {})[row["setting"]] = row
    lines = [
        "| algo | one program: env steps/s | overlapped: env steps/s | overlapped / one program "
        "| compile, one program (s) | compile, overlapped (s) |",
        "|---|---|---|---|---|---|",
    ]
    for algo, by_setting in rates.items():
        one, both = by_setting["paper_one_program"], by_setting["paper_overlapped"]
        ratio = both["env_steps_per_second"] / one["env_steps_per_second"]
        lines.append(
            f"| {algo} | {one['env_steps_per_second']:,.0f} | {both['env_steps_per_second']:,.0f} "
            f"| {ratio:.2f} | {one['compile_seconds']:.1f} | {both['compile_seconds']:.1f} |"
        )
    first = data["results"][0]
    lines += [
        "",
        f"The paper's MPE setting, one seed; each rate the median of {first['repeats']} chunks "
        f"of {first['iterations_timed']} iterations, every entry's chunks in turns in one "
        "process; compile: building the training backend (its programs, the states and the "
        "evaluation's program).",
        _cite(data, name),
    ]
    return "\n".join(lines)


def sections(results: Path = RESULTS) -> dict[str, str]:
    """Every generated block of docs/performance.md, by name. A block whose JSON is not
    committed is left out (and the document's check then names it)."""

    def load(name: str) -> dict:
        return json.loads((results / name).read_text())

    def have(*names: str) -> bool:
        return all((results / name).exists() for name in names)

    blocks: dict[str, str] = {}
    if have("peer.json"):
        blocks["drift"] = drift_table(load("peer.json"), "peer.json")
    if have("main_job.json"):
        blocks["main-job"] = main_job_table(load("main_job.json"), "main_job.json")
    if have("throughput.json"):
        blocks["throughput"] = side_by_side_table(load("throughput.json"), "throughput.json")
    if have("seeds.json"):
        blocks["seeds"] = side_by_side_table(load("seeds.json"), "seeds.json")
    if have("trpo_step.json"):
        blocks["trpo-step"] = trpo_table(load("trpo_step.json"), "trpo_step.json")
    scaling = [
        (name, load(name))
        for name in (
            "scaling.json",
            "scaling-majority.json",
            "scaling-smax.json",
            "scaling-mamujoco.json",
        )
        if have(name)
    ]
    if scaling:
        blocks["scaling"] = scaling_table(scaling)
    if have("host_throughput.json"):
        blocks["host"] = host_table(load("host_throughput.json"), "host_throughput.json")
    if have("peer-before.json", "peer.json", "phases-before.json", "phases.json"):
        peer_after = load("peer.json")
        blocks["peer"] = "\n".join(
            [
                "### lvmarl against JaxMARL's IPPO (MPE simple_spread, discrete, its settings)",
                "",
                peer_table(load("peer-before.json"), peer_after, ("peer-before.json", "peer.json")),
                "",
                "### Where one iteration's time goes (ms per iteration of 2,048 env steps)",
                "",
                phases_table(
                    load("phases-before.json"),
                    load("phases.json"),
                    peer_after,
                    ("phases-before.json", "phases.json", "peer.json"),
                ),
            ]
        )
    if have("sequential-before.json", "sequential.json"):
        blocks["sequential"] = throughput_table(
            load("sequential-before.json"),
            load("sequential.json"),
            ("sequential-before.json", "sequential.json"),
        )
    if have("levers.json"):
        blocks["levers"] = levers_table(load("levers.json"), "levers.json")
    if have("overlap.json"):
        blocks["overlap"] = overlap_table(load("overlap.json"), "overlap.json")
    return blocks


def start_marker(name: str) -> str:
    return f"<!-- tables: {name} (python benchmarks/tables.py --write) -->"


def end_marker(name: str) -> str:
    return f"<!-- end of tables: {name} -->"


def document_blocks(text: str) -> dict[str, str]:
    """The generated blocks a document holds, by name (what lies between their markers)."""
    blocks = {}
    for part in text.split("<!-- tables: ")[1:]:
        name = part.split(" ", 1)[0]
        body = part.split("-->", 1)[1].split(end_marker(name), 1)[0]
        blocks[name] = body.strip("\n")
    return blocks


def write(document: Path, blocks: dict[str, str]) -> None:
    """Put each block into ``document`` between its markers (which must be there already)."""
    text = document.read_text()
    for name, body in blocks.items():
        start, end = start_marker(name), end_marker(name)
        if text.count(start) != 1 or text.count(end) != 1:
            raise SystemExit(f"{document}: no single pair of markers for the block {name!r}")
        before, rest = text.split(start, 1)
        after = rest.split(end, 1)[1]
        text = f"{before}{start}\n{body}\n{end}{after}"
    document.write_text(text)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--results", type=Path, default=RESULTS)
    parser.add_argument("--write", action="store_true", help=f"into {DOCUMENT.name}")
    args = parser.parse_args()
    blocks = sections(args.results)
    if args.write:
        write(DOCUMENT, blocks)
        return
    for name, body in blocks.items():
        print(f"{start_marker(name)}\n{body}\n{end_marker(name)}\n")


if __name__ == "__main__":
    main()
