"""The map on the web: XYZ tiles (``tiles``), the live tile store (``tilestore``), the offline
viewer and its static files (``viewer``, ``static/``), and publishing a map with its layers
(``publish``)."""
