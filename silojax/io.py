"""Results in HDF5 (+ XDMF for ParaView) and checkpoints, written so a kill loses little.

Layout of ``OUT.h5`` (T samples, N particle slots, B wall bins, W walls); README "Results":

    /scene                      JSON string of the scene (attribute ``json``)
    /time                       [T] s, end of each sample interval
    /particles/position         [T,N,2] m        /particles/velocity          [T,N,2] m/s
    /particles/angle            [T,N] rad        /particles/angular_velocity  [T,N] rad/s
    /particles/radius           [T,N] m          /particles/species, layer    [T,N] int
    /particles/active           [T,N] bool
    /walls/a, /walls/b          [W,2] m wall end points
    /walls/bin_wall             [B] wall of each bin; /walls/bin_start, bin_end [B,2] m
    /walls/bin_length           [B] m
    /walls/normal_force         [T,B] N, mean over the sample interval (push on the wall)
    /walls/tangential_force     [T,B] N, along a→b;  /walls/force [T,B,2] N (x, y)
    /walls/pressure             [T,B] Pa = normal_force / (bin_length · thickness)
    /walls/shear_stress         [T,B] Pa
    /energy/{kinetic_translational,kinetic_rotational,potential_gravity,elastic}  [T] J
    /counts/{active,step,rebuilds}  [T]

Crash safety: each chunk of samples goes to its own file ``OUT.h5.d/chunk_NNNNN.h5``
(written to a temporary name and renamed, so it is whole or absent), and ``OUT.h5`` is
re-made — also by rename — as a small file of HDF5 virtual datasets over the chunks. A
killed run therefore leaves a valid ``OUT.h5``, and ``--resume`` continues from every
finished chunk in the folder. The index is re-made after the first chunk and then after a
chunk when ``index_every`` seconds (2 s), and at least 20 times its last re-making's own
time, have passed since it last was: rewriting it costs time in the number of chunks ×
datasets, so re-making it after every one of many short chunks (small scenes, quick runs)
costs more than the simulation, while a chunk of a large scene takes longer than that and
is indexed as soon as it is written; the factor keeps the index under 5 % of the run as
the chunks pile up. ``finalize`` copies
everything into one self-contained ``OUT.h5`` and removes the folder.
"""
from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path

import h5py
import numpy as np


def results_dir(sub: str = "") -> Path:
    """Where notebooks and scripts write: ``$SILOJAX_RESULTS/sub`` if that is set, else
    ``results/sub`` under the project root (the nearest folder above the working directory
    that holds ``pyproject.toml``, so that a notebook opened from ``notebooks/`` writes beside
    the experiments), else under the working directory. Created if missing."""
    root = os.environ.get("SILOJAX_RESULTS")
    if root:
        out = Path(root) / sub
    else:
        here = Path.cwd().resolve()
        top = next((p for p in (here, *here.parents) if (p / "pyproject.toml").exists()), here)
        out = top / "results" / sub
    out.mkdir(parents=True, exist_ok=True)
    return out


def _atomic_h5(path: Path):
    tmp = path.with_name(path.name + ".tmp")
    return tmp, h5py.File(tmp, "w")


def check_resumable(path: str | os.PathLike, keep_samples: int) -> None:
    """ResultsError unless the results ``path`` (the chunk folder ``PATH.d`` of a run that
    was stopped, else the finalised file) hold the ``keep_samples`` samples written before
    the checkpoint a run resumes from."""
    path = Path(path)
    folder = path.with_name(path.name + ".d")
    if folder.exists():
        held = 0
        for c in folder.glob("chunk_*.h5"):
            with h5py.File(c, "r") as f:
                held += f["time"].shape[0]
    elif path.exists():
        with h5py.File(path, "r") as f:
            held = f["time"].shape[0]
    else:
        held = 0
    if held < keep_samples:
        raise ResultsError(f"resuming needs the {keep_samples} samples written before the checkpoint, but "
                           f"{path} holds {held}: was the results file moved or deleted?")


class ResultWriter:
    def __init__(self, path, scene_json: str, static: dict, keep_samples: int | None = None,
                 index_every: float = 10.0):
        """``keep_samples`` None: a fresh run (old results removed). Otherwise a resumed run
        keeps the first ``keep_samples`` samples already written (from the chunk folder of
        a killed run, or from a finalised file) and appends after them. ``index_every``:
        the least wall time in s between two re-makings of the index ``OUT.h5`` while the
        run goes on, or 20 times the last one's own time if longer (0: after every chunk)."""
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.dir = self.path.with_name(self.path.name + ".d")
        self.scene_json = scene_json
        self.static = static
        self.shapes: dict[str, list] = {}
        self.dtypes: dict[str, np.dtype] = {}
        self.chunks: list[Path] = []
        self.index_every = index_every
        self._indexed_at = None
        self._index_cost = 0.0  # s, the last re-making of the index
        if keep_samples is None:
            if self.dir.exists():
                shutil.rmtree(self.dir)
            if self.path.exists():
                self.path.unlink()
            self.dir.mkdir()
            return
        check_resumable(self.path, keep_samples)
        if not self.dir.exists():
            self.dir.mkdir()
            if keep_samples > 0:  # a finalised file: back to one chunk
                with h5py.File(self.path, "r") as f:
                    series = _series(f)
                self._write_chunk({k: v[:keep_samples] for k, v in series.items()})
                return
        total = 0
        for c in sorted(self.dir.glob("chunk_*.h5")):
            with h5py.File(c, "r") as f:
                n = f["time"].shape[0]
            if total + n <= keep_samples:
                self.chunks.append(c)
                self._note(c)
                total += n
            else:
                c.unlink()

    def _note(self, c: Path):
        """Record the datasets of a chunk file already on disk (a resumed run's)."""
        with h5py.File(c, "r") as f:
            def visit(name, obj):
                if isinstance(obj, h5py.Dataset):
                    self._add(name, obj)
            f.visititems(visit)

    def _add(self, name: str, array) -> None:
        self.shapes.setdefault(name, []).append(array.shape)
        self.dtypes[name] = array.dtype

    @property
    def n_samples(self) -> int:
        return sum(s[0] for s in self.shapes.get("time", []))

    def _write_chunk(self, samples: dict):
        arrays = {k: np.asarray(v) for k, v in samples.items()}
        if self.shapes and set(arrays) != set(self.shapes):
            new, gone = sorted(set(arrays) - set(self.shapes)), sorted(set(self.shapes) - set(arrays))
            raise ResultsError(
                f"{self.path}: this run writes other datasets than the samples already there "
                f"({'new: ' + ', '.join(new) if new else ''}{'; ' if new and gone else ''}"
                f"{'missing: ' + ', '.join(gone) if gone else ''}); was [output] particles or contacts "
                "changed since the run began? Resume with the same output settings, or start again with --overwrite")
        c = self.dir / f"chunk_{len(self.chunks):05d}.h5"
        tmp, f = _atomic_h5(c)
        with f:
            for k, v in arrays.items():
                f.create_dataset(k, data=v)
        os.replace(tmp, c)
        self.chunks.append(c)
        for k, v in arrays.items():  # from the arrays: no need to read the file back
            self._add(k, v)

    def append(self, samples: dict) -> None:
        self._write_chunk(samples)
        now = time.monotonic()
        wait = max(self.index_every, 20 * self._index_cost) if self.index_every > 0 else 0.0
        if self._indexed_at is None or now - self._indexed_at >= wait:
            self._write_index(virtual=True)
            self._indexed_at = time.monotonic()
            self._index_cost = self._indexed_at - now

    def _write_header(self, f):
        f.attrs["format"] = "silojax-results-1"
        g = f.create_dataset("scene", data=self.scene_json)
        g.attrs["json"] = self.scene_json
        for k, v in self.static.items():
            f.create_dataset(k, data=np.asarray(v))

    def _write_index(self, virtual: bool):
        tmp, f = _atomic_h5(self.path)
        with f:
            self._write_header(f)
            for name, shapes in self.shapes.items():
                total = sum(s[0] for s in shapes)
                full = (total,) + tuple(shapes[0][1:])
                if virtual:
                    lay = h5py.VirtualLayout(shape=full, dtype=self.dtypes[name])
                    t0 = 0
                    for c, s in zip(self.chunks, shapes):
                        src = h5py.VirtualSource(f"{self.dir.name}/{c.name}", name, shape=s)
                        lay[t0:t0 + s[0]] = src
                        t0 += s[0]
                    f.create_virtual_dataset(name, lay)
                else:
                    f.create_dataset(name, shape=full, dtype=self.dtypes[name])
            if not virtual:  # each chunk file opened once, all its datasets copied
                start = {name: 0 for name in self.shapes}
                for i, c in enumerate(self.chunks):
                    with h5py.File(c, "r") as src:
                        for name, shapes in self.shapes.items():
                            if i < len(shapes):
                                n = shapes[i][0]
                                f[name][start[name]:start[name] + n] = src[name][...]
                                start[name] += n
        os.replace(tmp, self.path)

    def finalize(self) -> None:
        """One self-contained file; the chunk folder is removed afterwards."""
        if self.chunks:
            self._write_index(virtual=False)
        else:
            tmp, f = _atomic_h5(self.path)
            with f:
                self._write_header(f)
            os.replace(tmp, self.path)
        shutil.rmtree(self.dir, ignore_errors=True)
        write_xdmf(self.path)


def set_attrs(path: str | os.PathLike, **attrs: object) -> None:
    """Set attributes on a finished results file (a sweep's case status and reason)."""
    with h5py.File(path, "a") as f:
        for k, v in attrs.items():
            f.attrs[k] = v


def _series(f) -> dict:
    """The per-sample datasets of an open results file (leading axis = time)."""
    T = f["time"].shape[0]
    out = {}

    def visit(name, obj):
        if isinstance(obj, h5py.Dataset) and name != "scene" and obj.ndim and obj.shape[0] == T \
                and (name == "time" or name.split("/")[0] in SERIES_GROUPS
                     or name.startswith("walls/") and name.split("/")[1] in SERIES_WALL_KEYS):
            out[name] = obj[()]
    f.visititems(visit)
    return out


SERIES_GROUPS = ("particles", "energy", "counts", "inlet", "bed", "outlet", "contacts")  # per-sample groups
SERIES_WALL_KEYS = ("normal_force", "tangential_force", "force", "pressure", "shear_stress")


def write_xdmf(h5path: str | os.PathLike) -> Path | None:
    """An XDMF (v3) file beside ``h5path`` so that ParaView opens the run: at each sample a
    particle grid (points with radius, species, ..., and velocity as one 3-vector with z = 0)
    and the walls' sensor bins as line cells carrying that sample's pressure and shear stress
    (Pa); with ``contacts/...`` (``runner.run(contacts=True)``) a line cell from disc i to disc
    j per contact, carrying its normal and tangential force (N): the force chains (the
    unused rows are the degenerate line (0, 0) with zero force). The arrays stay in the HDF5
    file; the XDMF only points at them."""
    h5path = Path(h5path)
    with h5py.File(h5path, "r") as f:
        if "particles/position" not in f:
            return None
        T, N, _ = f["particles/position"].shape
        times = f["time"][...]
        fdt = {k: f[f"particles/{k}"].dtype for k in f["particles"]}
        bins = None
        if "walls/bin_start" in f and "walls/pressure" in f:
            bins = (f["walls/bin_start"][...], f["walls/bin_end"][...],
                    [k for k in ("pressure", "shear_stress") if k in f["walls"]], f["walls/pressure"].dtype)
        contacts = None
        if "contacts/pair" in f:
            contacts = (f["contacts/pair"].shape[1], f["contacts/pair"].dtype, f["contacts/normal_force"].dtype)
    name = h5path.name

    def hdf(path, dims, dt):
        kind = "Float" if dt.kind == "f" else ("UChar" if dt.kind == "b" else "Int")
        return (f'<DataItem Format="HDF" NumberType="{kind}" Precision="{dt.itemsize}" '
                f'Dimensions="{" ".join(map(str, dims))}">{name}:{path}</DataItem>')

    def row(path, t, width, dt, comp=None):
        """Sample ``t`` of a [T, width] dataset, or component ``comp`` of a [T, width, 2] one."""
        if comp is None:
            return (f'<DataItem ItemType="HyperSlab" Dimensions="{width}">'
                    f'<DataItem Dimensions="3 2" Format="XML">{t} 0 1 1 1 {width}</DataItem>'
                    f'{hdf(path, (T, width), dt)}</DataItem>')
        return (f'<DataItem ItemType="HyperSlab" Dimensions="{width}">'
                f'<DataItem Dimensions="3 3" Format="XML">{t} 0 {comp} 1 1 1 1 {width} 1</DataItem>'
                f'{hdf(path, (T, width, 2), dt)}</DataItem>')

    def points(t):
        dt = fdt["position"]
        return (f'<DataItem ItemType="HyperSlab" Dimensions="{N} 2">'
                f'<DataItem Dimensions="3 3" Format="XML">{t} 0 0 1 1 1 1 {N} 2</DataItem>'
                f'{hdf("/particles/position", (T, N, 2), dt)}</DataItem>')

    def velocity(t):  # ParaView's glyphs want three components: (vx, vy, 0)
        vx, vy = (row("/particles/velocity", t, N, fdt["velocity"], c) for c in (0, 1))
        return (f'<Attribute Name="velocity" AttributeType="Vector" Center="Node">'
                f'<DataItem ItemType="Function" Function="JOIN($0, $1, 0 * $0)" Dimensions="{N} 3">'
                f'{vx}{vy}</DataItem></Attribute>')

    def walls(t):
        start, end, keys, dt = bins
        B = len(start)
        xy = " ".join(f"{v:.9g}" for v in np.concatenate([start, end]).ravel())
        conn = " ".join(f"{i} {B + i}" for i in range(B))
        attrs = "".join(f'<Attribute Name="wall {k.replace("_", " ")}" AttributeType="Scalar" Center="Cell">'
                        f'{row(f"/walls/{k}", t, B, dt)}</Attribute>' for k in keys)
        return (f'<Grid Name="walls" GridType="Uniform">'
                f'<Topology TopologyType="Polyline" NodesPerElement="2" NumberOfElements="{B}">'
                f'<DataItem Format="XML" NumberType="Int" Dimensions="{B} 2">{conn}</DataItem></Topology>'
                f'<Geometry GeometryType="XY"><DataItem Format="XML" Dimensions="{2 * B} 2">{xy}</DataItem>'
                f'</Geometry>{attrs}</Grid>')

    def contact_lines(t):  # force chains: a line from disc i to disc j per contact
        M, it, ft = contacts
        conn = (f'<DataItem ItemType="HyperSlab" Dimensions="{M} 2">'
                f'<DataItem Dimensions="3 3" Format="XML">{t} 0 0 1 1 1 1 {M} 2</DataItem>'
                f'{hdf("/contacts/pair", (T, M, 2), it)}</DataItem>')
        attrs = "".join(f'<Attribute Name="contact {k.replace("_", " ")}" AttributeType="Scalar" Center="Cell">'
                        f'{row(f"/contacts/{k}", t, M, ft)}</Attribute>' for k in ("normal_force", "tangential_force"))
        return (f'<Grid Name="contacts" GridType="Uniform">'
                f'<Topology TopologyType="Polyline" NodesPerElement="2" NumberOfElements="{M}">{conn}</Topology>'
                f'<Geometry GeometryType="XY">{points(t)}</Geometry>{attrs}</Grid>')

    grids = []
    for t in range(T):
        attrs = "".join(
            f'<Attribute Name="{a}" AttributeType="Scalar" Center="Node">'
            f'{row(f"/particles/{a}", t, N, fdt[a])}</Attribute>'
            for a in ("radius", "angular_velocity", "species", "layer", "active", "angle") if a in fdt)
        attrs += velocity(t) if "velocity" in fdt else ""
        particles = (f'<Grid Name="particles" GridType="Uniform">'
                     f'<Topology TopologyType="Polyvertex" NumberOfElements="{N}"/>'
                     f'<Geometry GeometryType="XY">{points(t)}</Geometry>{attrs}</Grid>')
        grids.append(f'<Grid Name="t{t}" GridType="Collection" CollectionType="Spatial">'
                     f'<Time Value="{times[t]:.9g}"/>{particles}{walls(t) if bins else ""}'
                     f'{contact_lines(t) if contacts else ""}</Grid>')
    xml = ('<?xml version="1.0" ?>\n<Xdmf Version="3.0"><Domain>'
           '<Grid Name="run" GridType="Collection" CollectionType="Temporal">'
           + "\n".join(grids) + "</Grid></Domain></Xdmf>\n")
    out = h5path.with_suffix(".xdmf")
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(xml)
    os.replace(tmp, out)
    return out


# --------------------------------------------------------------------------- checkpoints
def save_checkpoint(path: str | os.PathLike, leaves: dict, meta: dict) -> None:
    """Atomic .npz checkpoint: arrays plus a JSON ``meta`` string."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, __meta__=np.asarray(json.dumps(meta)), **{k: np.asarray(v) for k, v in leaves.items()})
    os.replace(tmp, path)


def save_state_h5(path: str | os.PathLike, leaves: dict, meta: dict, extra: dict | None = None) -> None:
    """A checkpoint as HDF5 (atomic): the state's arrays under ``state/`` (by their pytree
    path), ``meta`` as a JSON attribute, and ``extra`` datasets for readers without silojax."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp, f = _atomic_h5(path)
    with f:
        f.attrs["meta"] = json.dumps(meta)
        g = f.create_group("state")
        for k, v in leaves.items():
            g.create_dataset(k.replace("/", "|"), data=np.asarray(v))
        for k, v in (extra or {}).items():
            f.create_dataset(k, data=np.asarray(v), compression="gzip")
    os.replace(tmp, path)


def load_checkpoint(path: str | os.PathLike) -> tuple[dict[str, np.ndarray], dict]:
    """(leaves, meta) of a checkpoint: .npz (``save_checkpoint``) or .h5 (``save_state_h5``)."""
    if Path(path).suffix in (".h5", ".hdf5"):
        with h5py.File(path, "r") as f:
            meta = json.loads(f.attrs["meta"])
            leaves = {k.replace("|", "/"): f["state"][k][()] for k in f["state"]}
        return leaves, meta
    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(str(z["__meta__"]))
        leaves = {k: z[k] for k in z.files if k != "__meta__"}
    return leaves, meta


class ResultsError(ValueError):
    """A path that is not a silojax results file, or results a run cannot continue."""


def check_results(path: str | os.PathLike) -> Path:
    """``path`` as a Path, or ResultsError saying why it is not a readable results file."""
    path = Path(path)
    if not path.exists():
        raise ResultsError(f"results file '{path}' not found")
    if not h5py.is_hdf5(path):
        raise ResultsError(f"'{path}' is not a results file (HDF5, as written by silojax run or "
                           "silojax air); a scene file is run first: silojax run SCENE.toml -o OUT.h5")
    with h5py.File(path, "r") as f:
        if "scene" not in f or "json" not in f["scene"].attrs:
            raise ResultsError(f"'{path}' is HDF5 but not a silojax results file (no 'scene' record)")
    return path


def read_results(path: str | os.PathLike) -> dict:
    """All datasets of a results file as NumPy arrays (keys like 'particles/position');
    ResultsError when ``path`` is not one (``check_results``)."""
    out = {}
    with h5py.File(check_results(path), "r") as f:
        def visit(name, obj):
            if isinstance(obj, h5py.Dataset):
                out[name] = obj[()]
        f.visititems(visit)
        out["scene"] = json.loads(f["scene"].attrs["json"])
    return out
