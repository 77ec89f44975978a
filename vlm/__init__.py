"""vlm package of udav-toolkit (see DESIGN.md)."""
