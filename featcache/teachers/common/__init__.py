"""What the teachers share, each piece once: checkpoint files and their reading (``checkpoints``), whether one fits
(``fit``), frozen loading and random init (``frozen``), DINOv2 (``dinov2``), the 2D RoPE and the alternating
frame-wise/global blocks (``rope``), block shapes (``shapes``), and the pooled last-frame target of the geometry
teachers: its settings (``settings``), its spec and kind (``spec``), its frames (``frames``) and its body
(``pooled``)."""
