"""Scene encodings of the initialized motion: nearest-neighbour queries (``nn``), the BPS encoding
(``bps``) and the PointNet++ encoding (``pointnet2``)."""
