"""Small shared helpers: the primitives of artefact identity (``identity``: stable hashes, cache root, same-config
check; the records themselves are :mod:`seqampc.artefacts`),
command-line option checks (``options``), typed configs (``config``), command-line options generated from config
dataclasses (``cli_fields``), threads, provenance records and atomic file writes (``io``)."""
