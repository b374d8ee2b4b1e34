"""Row encodings (``--target-dtype``): a registry of ``RowEncoding`` codecs. A new encoding is one module that
subclasses ``RowEncoding`` and calls ``register_encoding``, imported here, and its name in the ``encodings`` of
each array kind that may be stored so (``featcache.arrays``)."""

from featcache.encodings.base import ENCODINGS, OWN_DTYPE, EncodingState, RowEncoding, register_encoding
from featcache.encodings.identity import IdentityEncoding
from featcache.encodings.int8 import INT8

__all__ = ["ENCODINGS", "INT8", "OWN_DTYPE", "EncodingState", "IdentityEncoding", "RowEncoding", "register_encoding"]
