"""Reading and writing meshes and scenes: OBJ, glTF/GLB, PLY/STL/OFF, zips; GLB, OBJ zip and USDZ out."""
