"""`sai-console metrics DATASET`: the paper's table over a dataset, printed and as CSV."""

from __future__ import annotations

from rich.console import Console
from rich.progress import track
from rich.table import Table

from datastore.catalog import EpisodeInfo, list_episodes
from datastore.labels import EpisodeLabels, load_labels, merge

from .config import MetricsConfig
from .metrics import DECIDED, HEADER, MetricRow, compute, table_rows, write_csv
from .proposals import method_of, propose


def dataset_rows(config: MetricsConfig, out: Console) -> list[MetricRow]:
    """The table's rows over the dataset's rollouts (what `sai-console metrics` prints)."""
    return compute(dataset_episodes(config, out))


def dataset_episodes(
    config: MetricsConfig, out: Console, *, required: bool = True
) -> list[tuple[EpisodeInfo, EpisodeLabels, str]]:
    """(info, merged labels, proposed outcome) of each of the dataset's rollouts: one pass. A
    rollout that did not finish (recorded aborted or recovered: stopped by hand, a process killed)
    is no trial and is left out, said so, unless a person labelled its outcome; the experiment
    runs that seed again. A dataset without rollouts is an error if `required`, else none."""
    infos, problems = list_episodes(config.dataset)
    for problem in problems:
        out.print(f"[yellow]skipped[/yellow] {problem}")
    rollouts = [info for info in infos if info.stage in config.stages]
    if not rollouts:
        if not required:
            return []
        raise ValueError(f"{config.dataset}: no episodes of stage {', '.join(config.stages)}")
    episodes = []
    unfinished = 0
    for info in track(rollouts, description="labels", console=out, transient=True):
        person = load_labels(info.path)
        if info.outcome not in DECIDED and not person.outcome:
            unfinished += 1
            continue
        proposed = propose(info.path, info) if config.auto else EpisodeLabels(method=method_of(info))
        episodes.append((info, merge(proposed, person), proposed.outcome))
    if unfinished:
        out.print(
            f"left out {unfinished} rollout{'s' if unfinished > 1 else ''} that did not finish (recorded aborted or"
            " recovered);"
            " label an outcome in review to count one"
        )
    return episodes


def run_metrics(config: MetricsConfig) -> None:
    out = Console()
    rows = dataset_rows(config, out)
    table = Table(*HEADER, title=f"{config.dataset}: {sum(row.rollouts for row in rows)} rollouts")
    for cells in table_rows(rows):
        table.add_row(*cells)
    out.print(table)
    if config.csv is not None:
        write_csv(rows, config.csv)
        out.print(f"metrics: wrote {config.csv}")
