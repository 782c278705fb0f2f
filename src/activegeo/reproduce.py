"""``activegeo reproduce --table T``: the paper's tables on SynthGeo, beside the paper's numbers.

Each table names the runs and evaluations it needs; :class:`~activegeo.pipeline.Workspace`
runs or reuses them (resumable), so tables that share runs (every table shares ``base`` and
``multiview``) pay for them once.  Output: ``OUT/tables/<T>.md`` and ``OUT/tables/<T>.json``.
Paper numbers are from SPEC §11 (MoP-UAV / ActiveGeo-858); ours are SynthGeo, so compare
shapes (which row wins, by how much, at how many views), not values.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from importlib import resources
from pathlib import Path

from activegeo.pipeline import DEMO_LAMBDA, Workspace, train_demo_stages
from activegeo.train.localizer import preset
from activegeo.utils.errors import UserError
from activegeo.utils.io import atomic_write_json, atomic_write_text, read_json

FIXED_KS = (1, 2, 3, 4, "random")
PAPER_FILE = "paper_numbers.json"


def _key(text: str):
    """A table key of :data:`PAPER_FILE`: the JSON value it spells (a tuple for a list), else the text."""
    try:
        value = json.loads(text)
    except json.JSONDecodeError:
        return text
    return tuple(value) if isinstance(value, list) else value


def load_paper_numbers() -> dict:
    """The paper's numbers per table (package data, SPEC §11), keyed as the tables look them up."""
    raw = json.loads(resources.files("activegeo").joinpath(PAPER_FILE).read_text(encoding="utf-8"))
    return {table: {_key(k): v for k, v in cells.items()} for table, cells in raw["tables"].items()}

BASELINE_LABELS = {"detgeo": "DetGeo-style", "ocgnet": "OCGNet-style", "recot": "ReCOT-style (6 steps)",
                   "trogeo": "TROGeo-style"}

PAPER = load_paper_numbers()


def _fmt(v, digits=3):
    return "—" if v is None else f"{v:.{digits}f}"


def _m(row: dict) -> str:
    return f"{row['miou']:.3f} / {row['acc25']:.3f} / {row['acc50']:.3f} ({row['avg_views']:.2f})"


NO_PRIOR_MOPT = "MoPT without the pose prior"


def _p(t) -> str:
    return "—" if t is None else f"{_fmt(t[0])} / {_fmt(t[1])} / {_fmt(t[2])} ({t[3]:.3f})"


def _mk(row: dict) -> str:
    return f"{row['miou']:.3f} ({row['acc50']:.3f})"


def _pk(t) -> str:
    return "—" if t is None else f"{t[0]:.3f} ({t[1]:.3f})"


class Tables:
    """Table builders over one workspace; each returns (markdown, json rows)."""

    def __init__(self, ws: Workspace):
        self.ws = ws

    # --- shared runs -------------------------------------------------------------------
    def core(self) -> str:
        """The demo's data and training runs; returns GRPO's run name."""
        self.ws.build_data()
        return train_demo_stages(self.ws)

    def fixed_rows(self, localizer: str, split: str = "test", prompt: str = "P+B+L") -> list[dict]:
        rows = []
        for k in FIXED_KS:
            loc = "base" if k == 1 and localizer == "base" else localizer
            rows.append(self.ws.evaluate(f"{split}-{prompt.replace('+', '')}-{localizer}-fixed{k}", loc,
                                         "fixed-k", split, prompt, k=k, label=f"{localizer} fixed {k}"))
        return rows

    def passive_active(self, prompt: str, split: str, grpo: str) -> tuple[dict, dict]:
        tag = f"{split}-{prompt.replace('+', '')}"
        mopt = self.ws.evaluate(f"{tag}-passive", "base", "passive", split, prompt, label="MoPT (passive)")
        active = self.ws.evaluate(f"{tag}-{grpo}", self.ws.agent_localizer, grpo, split, prompt, label="ActiveMoPT")
        return mopt, active

    # --- the tables --------------------------------------------------------------------
    def t1a(self):
        """Passive CVOGL baselines vs MoPT vs ActiveMoPT, point prompt, test and zero-shot."""
        grpo = self.core()
        ws = self.ws
        runs = {label: ws.baseline(arch) for arch, label in BASELINE_LABELS.items()}
        lines = ["| method | ours test | paper MoP-UAV | ours zero-shot | paper ActiveGeo-858 |",
                 "|---|---|---|---|---|"]
        table = []  # (label, test row, zero-shot row)
        # the baselines' decoders have no satellite map to add the pose prior to: they and a
        # MoPT row without it are the like-for-like comparison
        for arch, label in BASELINE_LABELS.items():
            table.append((label, *(ws.evaluate(f"{split}-P-baseline-{arch}", runs[label].name, "passive", split,
                                               "P", label=label, pose_prior=False) for split in ("test", "zeroshot"))))
        if ws.pose_prior:
            table.append((NO_PRIOR_MOPT, *(ws.evaluate(f"{split}-P-passive-noprior", "base", "passive", split, "P",
                                                       label=NO_PRIOR_MOPT, pose_prior=False)
                                           for split in ("test", "zeroshot"))))
        (mopt_t, active_t), (mopt_z, active_z) = (self.passive_active("P", s, grpo) for s in ("test", "zeroshot"))
        table += [("MoPT", mopt_t, mopt_z), ("ActiveMoPT", active_t, active_z)]
        rows = []
        for label, t, z in table:
            paper_t, paper_z = PAPER["1a"].get(label, (None, None))
            lines.append(f"| {label} | {_m(t)} | {_p(paper_t)} | {_m(z)} | {_p(paper_z)} |")
            rows += [t, z]
        steps = {k: preset(ws.preset, k).steps for k in ("baseline", "single")}
        note = (f"mIoU / Acc@.25 / Acc@.50 (Avg. views), point prompt. The baselines are trained for "
                f"{steps['baseline']} steps, MoPT's base for {steps['single']} (same batch, same small CNN "
                f"encoder): the `{ws.preset}` schedules on 2 CPU cores.")
        return "\n".join(lines) + "\n\n" + note, rows

    def t1b(self):
        return self._prompt_table("1b", ["B", "P+B"])

    def _prompt_table(self, key: str, prompts: list[str]):
        grpo = self.core()
        lines = ["| prompt | method | ours test | paper MoP-UAV | ours zero-shot | paper ActiveGeo-858 |",
                 "|---|---|---|---|---|---|"]
        rows = []
        for prompt in prompts:
            t = self.passive_active(prompt, "test", grpo)
            z = self.passive_active(prompt, "zeroshot", grpo)
            for i, method in enumerate(("MoPT", "ActiveMoPT")):
                paper = PAPER["1b"]
                lines.append(f"| {prompt} | {method} | {_m(t[i])} | {_p(paper.get((prompt, 'test', method)))} | "
                             f"{_m(z[i])} | {_p(paper.get((prompt, 'zeroshot', method)))} |")
                rows += [t[i], z[i]]
        return "\n".join(lines), rows

    def t1c(self):
        grpo = self.core()
        lines = ["| prompt | ours MoPT → ActiveMoPT | paper MoPT → ActiveMoPT |", "|---|---|---|"]
        rows = []
        for prompt in ("L", "P+L", "B+L", "P+B+L"):
            mopt, active = self.passive_active(prompt, "test", grpo)
            lines.append(f"| {prompt} | {_m(mopt)} → {_m(active)} | {_p(PAPER['1c'][(prompt, 'MoPT')])} → "
                         f"{_p(PAPER['1c'][(prompt, 'ActiveMoPT')])} |")
            rows += [mopt, active]
        return "\n".join(lines), rows

    def t2a(self):
        ws = self.ws
        self.core()
        ws.localizer("multiview-reuse", "multiview", init="base", reuse_init=True)
        ws.localizer("multiview-nopi", "multiview", init="base", use_pi=False)
        variants = [("reuse Attn_init + PI", "multiview-reuse"), ("Attn_init + Attn_mv", "multiview-nopi"),
                    ("Attn_init + Attn_mv + PI", "multiview")]
        return self._fixed_table(variants, PAPER["2a"])

    def t3a(self):
        ws = self.ws
        self.core()
        variants = []
        for tau in (0.3, 0.5, 0.7):
            name = "multiview" if tau == 0.5 else f"multiview-tau{tau}"
            if tau != 0.5:
                ws.localizer(name, "multiview", init="base", tau=tau)
            variants.append((f"τ = {tau}", name))
        return self._fixed_table(variants, {f"τ = {t}": v for t, v in PAPER["3a"].items()})

    def _fixed_table(self, variants, paper, first: str = "localizer", ours=_mk, theirs=_pk,
                     note: str = "mIoU (Acc@.50), test split, P+B+L."):
        """Rows = localizer runs, columns = fixed 1/2/3/4/Random views, ours beside the paper's."""
        head = f"| {first} | " + " | ".join(f"{k} view(s) ours | paper" for k in FIXED_KS) + " |"
        lines = [head, "|---|" + "---|---|" * len(FIXED_KS)]
        rows = []
        for label, run in variants:
            found = self.fixed_rows(run)
            rows += found
            cells = [f"{ours(r)} | {theirs(p)}" for r, p in zip(found, paper[label], strict=True)]
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
        return "\n".join(lines) + "\n\n" + note, rows

    def t2b(self):
        grpo = self.core()
        ws = self.ws
        rows = [ws.evaluate("test-PBL-passive", "base", "passive", "test", "P+B+L", label="passive"),
                ws.evaluate("test-PBL-sft", ws.agent_localizer, "sft", "test", "P+B+L", label="SFT"),
                ws.evaluate(f"test-PBL-{grpo}", ws.agent_localizer, grpo, "test", "P+B+L", label="SFT+GRPO")]
        return self._method_table(rows, PAPER["2b"], ["passive", "SFT", "SFT+GRPO"])

    def _method_table(self, rows, paper, keys):
        """Rows (reused evaluations may carry another table's label) named by this table's keys."""
        lines = ["| method | ours mIoU / Acc@.25 / Acc@.50 (views) | paper |", "|---|---|---|"]
        for r, k in zip(rows, keys, strict=True):
            lines.append(f"| {k} | {_m(r)} | {_p(paper[k])} |")
        return "\n".join(lines) + "\n\nTest split, P+B+L.", [{**r, "label": k} for r, k in zip(rows, keys, strict=True)]

    def t3b(self):
        self.core()
        ws = self.ws
        rows = []
        for lam in (0.0, 0.01, 0.1):
            name = f"grpo-lam{lam}"
            ws.grpo(name, "sft", ws.agent_localizer, lam=lam)
            rows.append(ws.evaluate(f"test-PBL-{name}", ws.agent_localizer, name, "test", "P+B+L",
                                    label=f"λ = {lam}", extra={"lam": lam}))
        return self._method_table(rows, {f"λ = {k}": v for k, v in PAPER["3b"].items()},
                                  [f"λ = {lam}" for lam in (0.0, 0.01, 0.1)])

    def pi_weights(self):
        self.core()
        ws = self.ws
        lines = ["| (w_s, w_m, w_r) | ours mean over 2/3/4/Random views | paper |", "|---|---|---|"]
        rows = []
        for w in PAPER["pi-weights"]:
            name = "multiview" if w == (3, 1, 0.5) else "multiview-pi" + "-".join(str(x) for x in w)
            if name != "multiview":
                ws.localizer(name, "multiview", init="base", pi_weights=tuple(float(x) for x in w))
            found = self.fixed_rows(name)[1:]
            rows += found
            miou = sum(r["miou"] for r in found) / len(found)
            acc = sum(r["acc50"] for r in found) / len(found)
            lines.append(f"| {w} | {miou:.3f} ({acc:.3f}) | {_pk(PAPER['pi-weights'][w])} |")
        return "\n".join(lines), rows

    def supervision(self):
        self.core()
        self.ws.localizer("multiview-every", "multiview", init="base", every_step=True)
        variants = [("first + final", "multiview"), ("every step", "multiview-every")]
        return self._fixed_table(variants, PAPER["supervision"], first="supervision",
                                 ours=lambda r: f"{r['miou']:.3f}", theirs=lambda p: f"{p:.3f}",
                                 note="mIoU, test split, P+B+L.")

    def oracle_threshold(self):
        self.core()
        lines = ["| min gain | ours: trajectories improved | avg views | paper |", "|---|---|---|---|"]
        rows = []
        for gain in (0.0, 0.015, 0.03):
            name = "oracle" if gain == 0.015 else f"oracle-gain{gain}"
            run = self.ws.oracle(name, self.ws.agent_localizer, min_gain=gain)
            m = read_json(run / "metrics.json")
            rows.append({"min_gain": gain, **m})
            paper = PAPER["oracle-threshold"].get(gain)
            lines.append(f"| {gain} | {100 * m['improved_share']:.2f}% | {m['avg_views']:.2f} | "
                         f"{'—' if paper is None else f'{paper:.2f}%'} |")
        return "\n".join(lines), rows

    def view_distribution(self):
        grpo = self.core()
        m = self.ws.evaluate(f"test-PBL-{grpo}", self.ws.agent_localizer, grpo, "test", "P+B+L", label="SFT+GRPO")
        lines = ["| step | ours: top viewpoints (share) | paper |", "|---|---|---|"]
        for step in (2, 3):
            shares = m["view_histograms"].get(str(step))
            ours = "—" if shares is None else ", ".join(
                f"{v + 1} {100 * s:.2f}%" for v, s in sorted(enumerate(shares), key=lambda x: -x[1])[:5] if s > 0)
            paper = ", ".join(f"{v} {s:.2f}%" for v, s in PAPER["view-distribution"][step])
            lines.append(f"| {step} | {ours} | {paper} |")
        return "\n".join(lines), [m]

    def history(self):
        self.core()
        ws = self.ws
        ws.sft_on_visited("sft-nohist", ws.agent_localizer, use_history=False)
        ws.grpo("grpo-nohist", "sft-nohist", ws.agent_localizer, lam=DEMO_LAMBDA)
        rows = [ws.evaluate(f"test-PBL-grpo-lam{DEMO_LAMBDA}", ws.agent_localizer, f"grpo-lam{DEMO_LAMBDA}", "test", "P+B+L",
                            label="with history"),
                ws.evaluate("test-PBL-grpo-nohist", ws.agent_localizer, "grpo-nohist", "test", "P+B+L",
                            label="without history")]
        return self._method_table(rows, PAPER["history"], ["with history", "without history"])

    def aux(self):
        """Ours (SPEC §5): the single-view base with and without the target-centre auxiliary."""
        ws = self.ws
        ws.build_data()
        ws.localizer("base", "single")
        ws.localizer("base-noaux", "single", aux_centre=False)
        lines = ["| base localizer | test P+B+L | zero-shot P+B |", "|---|---|---|"]
        rows = []
        for label, run in (("with the auxiliary", "base"), ("without the auxiliary", "base-noaux")):
            # the base's passive evaluations are the demo's own
            suffix = "passive" if run == "base" else f"{run}-passive"
            found = [ws.evaluate(f"{split}-{prompt.replace('+', '')}-{suffix}", run, "passive", split, prompt,
                                 label=label) for split, prompt in (("test", "P+B+L"), ("zeroshot", "P+B"))]
            lines.append(f"| {label} | {_m(found[0])} | {_m(found[1])} |")
            rows += [{**r, "label": label} for r in found]  # a reused evaluation has the demo's label
        note = ("mIoU / Acc@.25 / Acc@.50 (views), passive (1 view). Not in the paper: the auxiliary is "
                "ours (cross-entropy of the satellite-cell logits against the target centre's cell).")
        return "\n".join(lines) + "\n\n" + note, rows

    def agent(self):
        """Ours: every policy on test (P+B+L) and zero-shot (P+B) in one table, with the
        multi-view localizer's own 1-view row."""
        self.core()
        ws = self.ws
        lams = (0.0, DEMO_LAMBDA, 0.1)
        active = ws.agent_localizer
        for lam in lams:
            ws.grpo(f"grpo-lam{lam}", "sft", active, lam=lam)
        lines = ["| split | prompt | method | mIoU | Acc@.25 | Acc@.50 | Avg. Views | Avg. flown (°) |",
                 "|---|---|---|---|---|---|---|---|"]
        rows = []
        for split, prompt in (("test", "P+B+L"), ("zeroshot", "P+B")):
            tag = f"{split}-{prompt.replace('+', '')}"
            # (evaluation name, localizer, policy, k, label); names shared with the demo and 2a
            plan = [(f"{tag}-passive", "base", "passive", 1, "passive (MoPT base, 1 view)"),
                    (f"{tag}-multiview-fixed1", "multiview", "fixed-k", 1, "multi-view localizer, 1 view"),
                    (f"{tag}-fixed2", active, "fixed-k", 2, "fixed 2 views"),
                    (f"{tag}-{active}-fixed3", active, "fixed-k", 3, "fixed 3 views"),
                    (f"{tag}-{active}-fixed4", active, "fixed-k", 4, "fixed 4 views"),
                    (f"{tag}-random", active, "fixed-k", "random", "random 1-4 views"),
                    (f"{tag}-best-order", active, "best-order", 2, "best fixed order (chosen on train)"),
                    (f"{tag}-sft", active, "sft", 2, "SFT")]
            plan += [(f"{tag}-grpo-lam{lam}", active, f"grpo-lam{lam}", 2, f"SFT+GRPO (λ={lam})") for lam in lams]
            plan.append((f"{tag}-oracle", active, "oracle", 2, "greedy oracle (uses GT)"))
            for name, loc, policy, k, label in plan:
                r = {**ws.evaluate(name, loc, policy, split, prompt, k=k, label=label), "label": label}
                flown = _fmt(r.get("avg_flown_deg"), 1)
                lines.append(f"| {split} | {prompt} | {label} | {r['miou']:.3f} | {r['acc25']:.3f} | "
                             f"{r['acc50']:.3f} | {r['avg_views']:.2f} | {flown} |")
                rows.append(r)
        note = ("Not a paper table: Tables 2(b) and 3(b) with every reference policy beside them. The "
                "multi-view localizer's own 1-view row separates what stage 1's extra decoder training "
                "gives from what extra views give. Avg. flown: degrees flown around the scene centre "
                "per episode, what GRPO's movement cost (--lam-move) charges.")
        return "\n".join(lines) + "\n\n" + note, rows

    def delta_rho(self):
        self.core()
        ws = self.ws
        ws.grpo("grpo-nodrho", "sft", ws.agent_localizer, lam=DEMO_LAMBDA, delta_rho=False)
        rows = [ws.evaluate(f"test-PBL-grpo-lam{DEMO_LAMBDA}", ws.agent_localizer, f"grpo-lam{DEMO_LAMBDA}", "test", "P+B+L",
                            label="with Δρ"),
                ws.evaluate("test-PBL-grpo-nodrho", ws.agent_localizer, "grpo-nodrho", "test", "P+B+L", label="without Δρ")]
        return self._method_table(rows, PAPER["delta-rho"], ["with Δρ", "without Δρ"])


TABLES: dict[str, tuple[str, Callable[[Tables], tuple[str, list]]]] = {
    "1a": ("Table 1(a): point prompt, test and zero-shot", Tables.t1a),
    "1b": ("Table 1(b): B and P+B prompts, test and zero-shot", Tables.t1b),
    "1c": ("Table 1(c): prompt combinations with text, test", Tables.t1c),
    "2a": ("Table 2(a): multi-view localizer variants at fixed view counts", Tables.t2a),
    "2b": ("Table 2(b): passive vs SFT vs SFT+GRPO", Tables.t2b),
    "3a": ("Table 3(a): success threshold τ of the PI loss", Tables.t3a),
    "3b": ("Table 3(b): view cost λ of GRPO", Tables.t3b),
    "pi-weights": ("Appendix: PI loss weights", Tables.pi_weights),
    "supervision": ("Appendix: supervision at first + final vs every step", Tables.supervision),
    "oracle-threshold": ("Appendix: oracle gain threshold and share of improved trajectories",
                         Tables.oracle_threshold),
    "view-distribution": ("Appendix: viewpoints chosen at steps 2 and 3", Tables.view_distribution),
    "history": ("Appendix: observation-history embedding on / off", Tables.history),
    "delta-rho": ("Appendix: Δρ fallback reward on / off", Tables.delta_rho),
    "aux": ("Ours: the target-centre auxiliary on / off (single-view base)", Tables.aux),
    "agent": ("Ours: every policy, test and zero-shot", Tables.agent),
}


def reproduce(table: str, out: str | Path, preset: str = "demo", seed: int = 0, workers: int = 2,
              progress: bool = True) -> Path:
    """Run or reuse what ``table`` needs; write ``OUT/tables/<table>.md`` and ``.json``."""
    if table == "seeds":  # several workspaces, one per training seed
        from activegeo.seeds import DEFAULT_SEEDS, write_seeds_table

        seeds = tuple(dict.fromkeys((seed, *(s for s in DEFAULT_SEEDS if s != seed))))
        return write_seeds_table(out, preset, seeds, workers, progress)
    if table not in TABLES:
        raise UserError(f"unknown table {table!r} (choose from {', '.join([*TABLES, 'seeds'])})")
    title, build = TABLES[table]
    ws = Workspace(out, preset, seed, workers, progress=progress)
    markdown, rows = build(Tables(ws))
    text = (f"## {title}\n\nSynthGeo `{preset}` (seed {seed}); paper numbers from MoP-UAV / ActiveGeo-858 "
            f"(SPEC §11). Cells: mIoU / Acc@.25 / Acc@.50 (Avg. Views) unless the table says otherwise.\n\n"
            f"{markdown}\n")
    path = Path(out) / "tables" / f"{table}.md"
    atomic_write_text(path, text)
    atomic_write_json(path.with_suffix(".json"), {"table": table, "title": title, "preset": preset, "seed": seed,
                                                  "rows": [_strip(r) for r in rows], "stages": ws.log.lines})
    return path


def _strip(row: dict) -> dict:
    return {k: v for k, v in row.items() if k not in ("view_histograms", "history", "config")}
