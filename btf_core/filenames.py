"""The file names of a capture folder: what ``btf synth`` and ``btf capture`` write and ``btf prepare``
finds. Spelled once, here."""

#: the four scans, in the order taken (the sample turned 90 degrees clockwise between them)
SCANS = ("scan_0.tif", "scan_90.tif", "scan_180.tif", "scan_270.tif")
#: the ColorChecker's grey row
COLORCHECKER = "colorchecker.tif"
#: the capture manifest of ``btf capture``
CAPTURE_MANIFEST = "capture.json"
