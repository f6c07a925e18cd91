"""Importers of existing datasets into the pair-dataset format v1 (``astrofeat import``)."""
