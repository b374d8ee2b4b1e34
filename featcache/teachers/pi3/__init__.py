"""Pi3 (yyfz/Pi3), the geometry teacher of GLaD's encoder ablation: its trunk, weights and preprocessing."""
