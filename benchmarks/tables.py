"""Markdown tables of the committed benchmark JSON (``benchmarks/results/``), for
docs/performance.md: each number in those tables comes from one file, with its command,
machine and date beside it.

    python benchmarks/tables.py [--results benchmarks/results]

prints the section that docs/performance.md holds between its ``<!-- tables -->`` markers; a
test checks that the two agree.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

RESULTS = Path(__file__).parent / "results"
PHASES = ("rollout", "advantages", "actors", "critics", "update", "iteration")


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
    for phase in PHASES:
        cells = []
        for row in after["phases"]:
            old = by_variant.get(row["variant"], {}).get(f"{phase}_ms")
            cells.append(f"{old:.1f}" if old is not None else "–")
            cells.append(f"{row[f'{phase}_ms']:.1f}")
        lines.append(f"| {phase} | " + " | ".join(cells) + f" | {peer_ms.get(phase, '–')} |")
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
    steps = "; ".join(f"{k}: {v['us_per_step']:.0f} µs" for k, v in levers["actor_step"].items())
    lines += ["", f"One actor step (forward, backward, Adam, diagnostics): {steps}.", ""]
    lines.append(f"{_source(levers, name)}")
    return "\n".join(lines)


def section(results: Path = RESULTS) -> str:
    """The whole generated section of docs/performance.md."""

    def load(name: str) -> dict:
        return json.loads((results / name).read_text())

    peer_before, peer_after = load("peer-before.json"), load("peer.json")
    parts = [
        "### lvmarl against JaxMARL's IPPO (MPE simple_spread, discrete, its settings)",
        "",
        peer_table(peer_before, peer_after, ("peer-before.json", "peer.json")),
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
    if (results / "sequential.json").exists():
        parts += [
            "",
            "### HAPPO and clip-HAPPO at the paper's MPE setting",
            "",
            throughput_table(
                load("sequential-before.json"),
                load("sequential.json"),
                ("sequential-before.json", "sequential.json"),
            ),
        ]
    if (results / "levers.json").exists():
        parts += [
            "",
            "### Levers, each an A/B pair in one process (ippo at the settings above)",
            "",
            levers_table(load("levers.json"), "levers.json"),
        ]
    return "\n".join(parts) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--results", type=Path, default=RESULTS)
    print(section(parser.parse_args().results), end="")


if __name__ == "__main__":
    main()
