r"""Slabs from every file a user has: layers ``[first, last)`` of a volume file, read without
the rest.

A bricked render (:mod:`mi_opacorr.bricks`) gives each worker a slab of z layers and its
apron; the worker reads only those. z is the slowest axis in every format here, so a slab is
one contiguous byte range of the data:

- **uncompressed** (raw, ``.vol``, ``.dat``, ``.vvd``, ``.npy``, NRRD ``raw``, MetaImage
  uncompressed, NIfTI ``.nii``): memory-mapped at the range's offset;
- **compressed** (NRRD ``gzip``/``bzip2``, MetaImage ``CompressedData = True`` (zlib),
  NIfTI ``.nii.gz``): decompressed sequentially from the start, the bytes before the range
  discarded in chunks of :data:`CHUNK_BYTES`, the range kept: memory is the slab plus one
  chunk, whatever the file's size;
- **one page or one file a slice** (a multi-page TIFF, a folder of TIFFs, a DICOM series
  folder): those pages or files only.

Each :class:`SlabFile` also gives the volume's header (:meth:`SlabFile.header`: dims, type and
placement exactly as :func:`mi_opacorr.load_volume` reads them, the data a zero-memory
stand-in of the right shape and type).
"""

from __future__ import annotations

import bz2
import gzip
import struct
import zlib
from pathlib import Path

import numpy as np

from .volume_io import Volume, VolumeError, detect_format, load_volume, nrrd_placement

#: Bytes decompressed at a time (ahead of a slab's range: discarded; inside: kept): the
#: chunk in hand beside the slab is a worker's only overhead on a compressed file.
CHUNK_BYTES = 2**20

#: Formats read by memory mapping whatever their header (load_volume's mapped path).
MAPPED_FORMATS = ("raw", "vol", "dat", "vvd")


def stand_in(dtype, shape: tuple) -> np.ndarray:
    """An array of ``shape`` and ``dtype`` that holds no memory (a header's data)."""
    return np.broadcast_to(np.zeros((), np.dtype(dtype).newbyteorder("=")), shape)


class SlabFile:
    """A volume file read slab by slab (see the module docstring)."""

    def __init__(self, path: Path, volume: Volume) -> None:
        self.path = Path(path)
        self.volume = volume  # placement, dims, dtype (data: a stand-in or a memmap)

    def header(self) -> Volume:
        return self.volume

    @property
    def plane(self) -> int:
        nx, ny, _ = self.volume.dims
        return nx * ny

    def read(self, first: int, last: int) -> np.ndarray:
        """Layers ``first:last`` as ``[last - first, ny, nx]`` in the native byte order."""
        raise NotImplementedError

    def layers(self, first: int, last: int):
        """Layers ``first:last`` to be read a few at a time, in order (what packing a slab
        does): a :class:`Layers` view that reads each part when indexed, so that no more
        than one part is held beside what the reader keeps."""
        return Layers(self, first, last)


class Layers:
    """Layers ``[first, last)`` of a :class:`SlabFile`, read when indexed (``layers[a:b]``
    reads layers ``first + a .. first + b``): an array-like of the slab's shape and type for
    :func:`mi_opacorr.storage.plugin_properties`, which reads its grid in parts."""

    ndim = 3

    def __init__(self, file: SlabFile, first: int, last: int) -> None:
        nx, ny, _ = file.volume.dims
        self.file, self.first = file, first
        self.shape = (last - first, ny, nx)
        self.dtype = np.dtype(file.volume.data.dtype).newbyteorder("=")
        self.size = int(np.prod(self.shape))

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        whole = self[:]  # every layer at once (a float32 grid's linear words)
        return whole if dtype is None else whole.astype(dtype)

    def __getitem__(self, part: slice) -> np.ndarray:
        start, stop, step = part.indices(self.shape[0])
        if step != 1:
            raise IndexError("a slab's layers are read in contiguous parts")
        return self.file.read(self.first + start, self.first + max(start, stop))


class MappedSlabs(SlabFile):
    """Uncompressed data at a byte offset of a file: memory-mapped."""

    def __init__(self, path, volume, data_file: Path, offset: int, dtype) -> None:
        super().__init__(path, volume)
        self.data_file, self.offset, self.dtype = Path(data_file), int(offset), np.dtype(dtype)

    def read(self, first: int, last: int) -> np.ndarray:
        nx, ny, _ = self.volume.dims
        data = np.memmap(self.data_file, self.dtype, "r",
                         offset=self.offset + first * self.plane * self.dtype.itemsize,
                         shape=(last - first, ny, nx))
        return data if self.dtype.isnative else data.astype(self.dtype.newbyteorder("="))

    def layers(self, first: int, last: int):
        # the mapping itself: storage.slab reads a memmap's parts with file reads
        return self.read(first, last)


class StreamedSlabs(SlabFile):
    """Compressed data: decompressed from the start, the slab's range kept."""

    def __init__(self, path, volume, data_file: Path, offset: int, dtype, codec: str,
                 skip: int = 0) -> None:
        super().__init__(path, volume)
        self.data_file, self.offset = Path(data_file), int(offset)  # where the stream starts
        self.dtype, self.codec = np.dtype(dtype), codec
        self.skip = int(skip)  # decompressed bytes ahead of the data (NIfTI's header)
        self._cursor: StreamCursor | None = None  # where the last read ended

    def _chunks(self):
        """The decompressed bytes, chunk by chunk."""
        with open(self.data_file, "rb") as raw:
            raw.seek(self.offset)
            if self.codec == "zlib":
                inflate = zlib.decompressobj()
                while block := raw.read(CHUNK_BYTES // 4):
                    yield inflate.decompress(block)
                yield inflate.flush()
                return
            stream = gzip.GzipFile(fileobj=raw) if self.codec == "gzip" else bz2.BZ2File(raw)
            with stream:
                while block := stream.read(CHUNK_BYTES):
                    yield block

    def read(self, first: int, last: int) -> np.ndarray:
        """Layers ``first:last``, the stream resumed where the last read ended when they
        follow it (a slab read in parts decompresses the file once), else restarted."""
        nx, ny, _ = self.volume.dims
        start = self.skip + first * self.plane * self.dtype.itemsize
        size = (last - first) * self.plane * self.dtype.itemsize
        cursor = self._cursor
        if cursor is None or start < cursor.position:
            cursor = self._cursor = StreamCursor(self._chunks())
        out = cursor.take(start, size)
        if len(out) < size:
            raise VolumeError(f"{self.path}: its compressed data end before layer {last} "
                              f"({cursor.position} of {start + size} bytes); the file is "
                              "truncated")
        data = np.frombuffer(out, self.dtype).reshape(last - first, ny, nx)
        return data.astype(self.dtype.newbyteorder("="), copy=False)


class StreamCursor:
    """A position in a stream of decompressed chunks: :meth:`take` skips to a byte offset
    at or after it and returns the bytes from there, keeping the rest of its chunk."""

    def __init__(self, chunks) -> None:
        self.chunks = chunks
        self.position = 0  # the stream's offset of ``pending``'s first byte
        self.pending = memoryview(b"")

    def take(self, start: int, size: int) -> bytearray:
        """``size`` bytes from offset ``start`` (``>= position``; fewer at the stream's end)."""
        out = bytearray()
        while len(out) < size:
            if not self.pending:
                block = next(self.chunks, None)
                if block is None:
                    break
                self.pending = memoryview(block)
            skip = max(0, start + len(out) - self.position)
            if skip >= len(self.pending):  # wholly before the range
                self.position += len(self.pending)
                self.pending = memoryview(b"")
                continue
            piece = self.pending[skip:skip + size - len(out)]
            out += piece
            used = skip + len(piece)
            self.pending = self.pending[used:]
            self.position += used
        return out


class PageSlabs(SlabFile):
    """A TIFF stack: one page (or one file) a slice."""

    def __init__(self, path, volume, files: list[Path] | None) -> None:
        super().__init__(path, volume)
        self.files = files  # None: the pages of one multi-page file

    def read(self, first: int, last: int) -> np.ndarray:
        import tifffile
        if self.files is not None:
            return np.stack([tifffile.imread(str(f)) for f in self.files[first:last]])
        with tifffile.TiffFile(str(self.path)) as tif:
            return np.stack([tif.pages[k].asarray() for k in range(first, last)])


class SeriesSlabs(SlabFile):
    """A DICOM series: one file a slice, in the order SimpleITK's series reader sorts them
    (by position); a slab reads its files alone."""

    def __init__(self, path, volume, files: list[str]) -> None:
        super().__init__(path, volume)
        self.files = files

    def read(self, first: int, last: int) -> np.ndarray:
        import SimpleITK as sitk  # noqa: N813
        nx, ny, _ = self.volume.dims
        image = sitk.ReadImage(self.files[first:last])
        return sitk.GetArrayFromImage(image).reshape(last - first, ny, nx)


# --------------------------------------------------------------------------- opening


def open_slabs(path, options: dict | None = None) -> SlabFile:
    """The file's :class:`SlabFile` (``options``: load_volume's format, dims, dtype,
    spacing, byte_order)."""
    options = dict(options or {})
    path = Path(path)
    kind = options.get("format") or (detect_format(path) if path.exists() else "raw")
    if kind in MAPPED_FORMATS or kind == "numpy":
        volume = load_volume(path, mapped=True, **options)
        if kind == "numpy" and not isinstance(volume.data, np.memmap):
            volume = Volume(np.load(path, mmap_mode="r"), volume.spacing, volume.origin,
                            volume.direction, path)
        if not isinstance(volume.data, np.memmap):
            raise VolumeError(f"{path}: a bricked render maps this {kind} file's data, which "
                              "must be in the machine's byte order")
        data = volume.data
        return MappedSlabs(path, volume, data.filename, data.offset, data.dtype)
    opener = {"nrrd": _nrrd, "metaimage": _metaimage, "nifti": _nifti, "tiff": _tiff,
              "dicom": _dicom}.get(kind)
    if opener is None:
        raise VolumeError(f"{path}: a bricked render reads {kind} data slab by slab only for "
                          "raw, .vol, .dat, .vvd, .npy, NRRD, MetaImage, NIfTI, TIFF and DICOM "
                          "series; convert it (e.g. save it as NRRD)")
    volume = opener(path, options)
    if options.get("spacing") is not None:
        volume.volume = Volume(volume.volume.data, options["spacing"], volume.volume.origin,
                               volume.volume.direction, path)
    return volume


def _codec(path: Path, name: str) -> str | None:
    name = str(name).lower()
    if name in ("raw",):
        return None
    if name in ("gzip", "gz"):
        return "gzip"
    if name in ("bzip2", "bz2"):
        return "bz2"
    raise VolumeError(f"{path}: NRRD encoding {name!r} cannot be read in slabs (raw, gzip, "
                      "bzip2 can)")


def _nrrd(path: Path, options: dict) -> SlabFile:
    import nrrd
    from nrrd.reader import _determine_datatype
    try:
        with open(path, "rb") as fh:
            header = nrrd.read_header(fh)
            offset = fh.tell()
    except (nrrd.NRRDError, ValueError, OSError) as e:
        raise VolumeError(f"{path}: not a readable NRRD file ({e})") from None
    if int(header.get("dimension", 0)) != 3:
        raise VolumeError(f"{path}: NRRD dimension {header.get('dimension')}; a scalar 3D "
                          "volume is needed")
    if header.get("line skip", header.get("lineskip", 0)) or \
            header.get("byte skip", header.get("byteskip", 0)):
        raise VolumeError(f"{path}: NRRD 'line skip'/'byte skip' cannot be read in slabs")
    data_file = header.get("data file", header.get("datafile"))
    if data_file is not None:
        data_file = Path(data_file) if Path(data_file).is_absolute() else path.parent / data_file
        offset = 0
    dtype = _determine_datatype(header)
    nx, ny, nz = (int(n) for n in header["sizes"])
    volume = Volume(stand_in(dtype, (nz, ny, nx)), *nrrd_placement(path, header), path)
    codec = _codec(path, header.get("encoding", "raw"))
    if codec is None:
        return MappedSlabs(path, volume, data_file or path, offset, dtype)
    return StreamedSlabs(path, volume, data_file or path, offset, dtype, codec)


def _fields(path: Path) -> tuple[dict, int]:
    """A MetaImage header's fields and the byte offset after it (LOCAL data follows)."""
    fields, offset = {}, 0
    with open(path, "rb") as f:
        for line in f:
            offset += len(line)
            key, sep, value = line.decode("latin-1").partition("=")
            if sep:
                fields[key.strip().lower()] = value.strip()
            if key.strip().lower() == "elementdatafile":
                break
    return fields, offset


META_TYPES = {"met_uchar": "u1", "met_char": "i1", "met_ushort": "u2", "met_short": "i2",
              "met_uint": "u4", "met_int": "i4", "met_float": "f4", "met_double": "f8"}


def _metaimage(path: Path, options: dict) -> SlabFile:
    fields, offset = _fields(path)
    try:
        nx, ny, nz = (int(v) for v in fields["dimsize"].split())
        kind = np.dtype(META_TYPES[fields["elementtype"].lower()])
    except (KeyError, ValueError):
        raise VolumeError(f"{path}: a 3D MetaImage header needs DimSize and ElementType") \
            from None
    if fields.get("elementnumberofchannels", "1") != "1":
        raise VolumeError(f"{path}: a scalar 3D image is needed")
    big = fields.get("binarydataByteOrderMSB".lower(), fields.get("elementbyteordermsb",
                                                                  "False")).lower() == "true"
    kind = kind.newbyteorder(">" if big else "<")
    header = load_header_only(path)
    volume = Volume(stand_in(kind, (nz, ny, nx)), header.spacing, header.origin,
                    header.direction, path)
    data_file = fields["elementdatafile"]
    target = path if data_file.upper() == "LOCAL" else path.parent / data_file
    start = offset if data_file.upper() == "LOCAL" else 0
    if fields.get("compresseddata", "false").lower() == "true":
        return StreamedSlabs(path, volume, target, start, kind, "zlib")
    return MappedSlabs(path, volume, target, start, kind)


def _simpleitk(path: Path):
    """SimpleITK (the ``io`` extra), or one line naming the file and the fix."""
    try:
        import SimpleITK as sitk  # noqa: N813
    except ImportError:
        raise VolumeError(f"{path}: reading this format needs SimpleITK: pip install "
                          "'mi-opacorr[io]'") from None
    return sitk


def load_header_only(path: Path) -> Volume:
    """Placement of an ITK-read file (MetaImage, NIfTI) from its header alone, as
    :func:`mi_opacorr.load_volume` places it (SimpleITK's spacing, origin, direction)."""
    sitk = _simpleitk(path)
    reader = sitk.ImageFileReader()
    reader.SetFileName(str(path))
    try:
        reader.ReadImageInformation()
    except RuntimeError as e:
        raise VolumeError(f"{path}: SimpleITK cannot read its header ({str(e).strip()[-120:]})") \
            from None
    size = reader.GetSize()
    direction = np.asarray(reader.GetDirection(), np.float64).reshape(3, 3)
    return Volume(stand_in("u1", tuple(size[::-1])), reader.GetSpacing(), reader.GetOrigin(),
                  direction, path)


#: NIfTI-1 datatype codes -> numpy types.
NIFTI_TYPES = {2: "u1", 4: "i2", 8: "i4", 16: "f4", 64: "f8", 256: "i1", 512: "u2", 768: "u4"}


def _nifti(path: Path, options: dict) -> SlabFile:
    compressed = path.name.lower().endswith(".gz")
    with (gzip.open(path, "rb") if compressed else open(path, "rb")) as f:
        raw = f.read(348)
    if len(raw) < 348:
        raise VolumeError(f"{path}: not a NIfTI-1 file (shorter than its header)")
    order = "<" if struct.unpack("<i", raw[:4])[0] == 348 else ">"
    dim = struct.unpack(order + "8h", raw[40:56])
    datatype = struct.unpack(order + "h", raw[70:72])[0]
    slope, inter = struct.unpack(order + "2f", raw[112:120])
    vox_offset = int(struct.unpack(order + "f", raw[108:112])[0])
    if dim[0] < 3 or any(d > 1 for d in dim[4:dim[0] + 1]) or datatype not in NIFTI_TYPES:
        raise VolumeError(f"{path}: a scalar 3D NIfTI image is needed (dim {dim[:dim[0] + 1]}, "
                          f"datatype {datatype})")
    if slope not in (0.0, 1.0) or inter != 0.0:
        raise VolumeError(f"{path}: NIfTI intensity scaling (scl_slope {slope}, scl_inter "
                          f"{inter}) is not read in slabs")
    kind = np.dtype(NIFTI_TYPES[datatype]).newbyteorder(order)
    nx, ny, nz = dim[1:4]
    header = load_header_only(path)
    volume = Volume(stand_in(kind, (nz, ny, nx)), header.spacing, header.origin,
                    header.direction, path)
    if compressed:
        return StreamedSlabs(path, volume, path, 0, kind, "gzip", skip=vox_offset)
    return MappedSlabs(path, volume, path, vox_offset, kind)


def _tiff(path: Path, options: dict) -> SlabFile:
    import tifffile
    files = sorted(path.iterdir()) if path.is_dir() else None
    try:
        if files is not None:
            first = tifffile.imread(str(files[0]))
            shape, dtype = (len(files), *first.shape), first.dtype
        else:
            with tifffile.TiffFile(str(path)) as tif:
                page = tif.pages[0]
                shape, dtype = (len(tif.pages), *page.shape), page.dtype
    except (OSError, ValueError, IndexError, tifffile.TiffFileError) as e:
        raise VolumeError(f"{path}: not a readable TIFF stack ({e})") from None
    if len(shape) != 3:
        raise VolumeError(f"{path}: a TIFF stack of 2D gray slices is needed, got shape {shape}")
    return PageSlabs(path, Volume(stand_in(dtype, shape), path=path), files)


def _dicom(path: Path, options: dict) -> SlabFile:
    """A DICOM series folder: its files sorted as load_volume's series reader sorts them,
    the placement of its first two slices as SimpleITK places the whole series (origin,
    in-plane spacing, direction, and the slice spacing from their positions)."""
    sitk = _simpleitk(path)
    if not path.is_dir():
        raise VolumeError(f"{path}: a bricked render reads a DICOM series folder (one file a "
                          "slice), not a single DICOM file")
    files = list(sitk.ImageSeriesReader.GetGDCMSeriesFileNames(str(path)))
    if len(files) < 2:
        raise VolumeError(f"{path}: a DICOM series of at least 2 slices is needed, found "
                          f"{len(files)}")
    try:
        first = sitk.ReadImage(files[:2])
    except RuntimeError as e:
        raise VolumeError(f"{path}: SimpleITK cannot read it ({str(e).strip()[-120:]})") from None
    nx, ny = first.GetSize()[:2]
    dtype = sitk.GetArrayViewFromImage(first).dtype
    direction = np.asarray(first.GetDirection(), np.float64).reshape(3, 3)
    volume = Volume(stand_in(dtype, (len(files), ny, nx)), first.GetSpacing(), first.GetOrigin(),
                    direction, path)
    return SeriesSlabs(path, volume, files)
