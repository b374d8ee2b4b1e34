"""The teachers whose rows fill a store: one kind each (``featcache.teachers.kinds``: VGGT, Pi3, UniVLA's latent
action model), resolved into a picklable spec (``featcache.teachers.registry``), built from the pieces they share
(``featcache.teachers.common``)."""
