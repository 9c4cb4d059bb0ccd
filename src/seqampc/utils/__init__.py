"""Small shared helpers: artefact identity (``identity``: hashes, cache root, same-config check, is_current),
command-line option checks (``options``), typed configs (``config``), command-line options generated from config
dataclasses (``cli_fields``), threads, provenance records and atomic file writes (``io``)."""
