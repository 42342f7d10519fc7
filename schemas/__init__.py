"""Arrow schemas and typed records: the one source of truth for every column."""
