"""The plant a controller prints on: the emulated printer and scanner, or a real printer
through the bridge (layers out as bitmaps, scans back in)."""
