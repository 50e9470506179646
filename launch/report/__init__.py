"""``kth report``'s pieces: reading dirs (load), computing figures (figures), writing Markdown (markdown)."""
