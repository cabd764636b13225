"""A finished LeRobot dataset's camera videos joined into few large files (`gather_videos`).

lerobot appends each episode's video to its camera's latest MP4 file by copying that whole file, so
writing costs more the more the file holds. `lerobot_io.EpisodeWriter` therefore gives every episode's
video a file of its own while it writes, and once the dataset is finalized `gather_videos` joins them,
in episode order, into files of up to lerobot's usual size (each video packet copied once, never
re-encoded) and points the episodes' metadata at them. A file per episode and camera would not do for
the user: lerobot's decoder keeps every file it has read open (a descriptor and about 1 MB each), so a
DataLoader over 600 episodes of two cameras ran out of file descriptors at the common limit of 1024.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

MB = 1024**2  # lerobot's megabyte (`get_file_size_in_mb`)


def video_keys(root: Path) -> list[str]:
    """The dataset's features stored as videos."""
    features = json.loads((root / "meta" / "info.json").read_text())["features"]
    return [key for key, feature in features.items() if feature["dtype"] == "video"]


def gather_videos(root, file_mb: float) -> None:
    """Join the videos of the finalized LeRobot dataset at `root` into files of at most `file_mb` MB
    a camera (a larger episode's video keeps a file of its own), rewriting `meta/episodes` to match
    and recording the limit as the dataset's `video_files_size_in_mb`, which lerobot appends under if
    the dataset is recorded into later. The dataset is changed in place: call it on a folder no one
    reads yet."""
    root = Path(root)
    info_path = root / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    keys = video_keys(root)
    if not keys:
        return
    episode_files = sorted((root / "meta" / "episodes").rglob("*.parquet"))
    tables = [pq.read_table(path) for path in episode_files]
    rows = pa.concat_tables(tables)
    columns = {}
    for key in keys:
        columns.update(_gather(root, key, rows, info, file_mb))
    start = 0
    for path, table in zip(episode_files, tables):
        for name, values in columns.items():
            table = table.set_column(table.schema.get_field_index(name), table.schema.field(name),
                                     pa.array(values[start:start + len(table)], table.schema.field(name).type))
        _write_parquet(table, path)
        start += len(table)
    info["video_files_size_in_mb"] = file_mb
    info_path.write_text(json.dumps(info, indent=4))


def _gather(root: Path, key: str, rows: pa.Table, info: dict, file_mb: float) -> dict[str, list]:
    """Join camera `key`'s files (the episodes `rows` in order) into new ones; the new metadata columns."""
    from lerobot.datasets.video_utils import concatenate_video_files

    prefix = f"videos/{key}/"
    chunk, file, start, end = (rows.column(prefix + name).to_pylist()
                               for name in ("chunk_index", "file_index", "from_timestamp", "to_timestamp"))
    sources = list(dict.fromkeys(zip(chunk, file)))  # in episode order
    duration = {source: 0.0 for source in sources}  # of each file: where its last episode ends
    for source, to in zip(zip(chunk, file), end):
        duration[source] = max(duration[source], to)
    path = lambda c, f: root / info["video_path"].format(video_key=key, chunk_index=c, file_index=f)  # noqa: E731
    groups: list[list] = []
    size = 0
    for source in sources:
        source_size = path(*source).stat().st_size
        if not groups or size + source_size > file_mb * MB:
            groups.append([])
            size = 0
        groups[-1].append(source)
        size += source_size
    gathered = root / "videos" / f".{key}.gathering"
    shutil.rmtree(gathered, ignore_errors=True)
    placed = {}  # source -> (new chunk, new file, offset in seconds)
    for g, members in enumerate(groups):
        new = divmod(g, info["chunks_size"])
        target = gathered / Path(info["video_path"].format(video_key=key, chunk_index=new[0], file_index=new[1])).relative_to(
            Path("videos") / key)
        target.parent.mkdir(parents=True, exist_ok=True)
        if len(members) == 1:
            os.replace(path(*members[0]), target)
        else:
            concatenate_video_files([path(*m) for m in members], target)
        offset = 0.0
        for member in members:
            placed[member] = (*new, offset)
            offset += duration[member]
    shutil.rmtree(root / "videos" / key)
    os.replace(gathered, root / "videos" / key)
    new_places = [placed[source] for source in zip(chunk, file)]
    return {prefix + "chunk_index": [p[0] for p in new_places], prefix + "file_index": [p[1] for p in new_places],
            prefix + "from_timestamp": [p[2] + s for p, s in zip(new_places, start)],
            prefix + "to_timestamp": [p[2] + e for p, e in zip(new_places, end)]}


def _write_parquet(table: pa.Table, path: Path) -> None:
    """`table` to `path` through a file beside it, swapped in."""
    staging = path.with_name(f".{path.name}.part")
    pq.write_table(table, staging)
    os.replace(staging, path)
