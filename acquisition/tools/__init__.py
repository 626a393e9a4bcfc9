"""Offline tools on recordings: reprocessing (``offline``), the report, the localizer's
calibration from a phantom, and export."""
