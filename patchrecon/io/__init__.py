"""File formats: COLMAP (sparse via pycolmap, dense .bin maps), MVSNet (cam.txt, pair.txt, PFM), PLY."""
