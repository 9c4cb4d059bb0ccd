"""Small shared helpers: provenance records and atomic file writes."""
