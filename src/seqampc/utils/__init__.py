"""Small shared helpers: artefact identity (``identity``: hashes, cache root, same-config check, is_current),
command-line option checks (``options``), typed configs (``config``), threads, provenance records and atomic
file writes (``io``)."""
