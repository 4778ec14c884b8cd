"""The episode viewer: pages under ``/ui`` over evaluations and episodes, from the
orchestrator's records (:class:`~.catalog.StoreCatalog`) or from run directories on disk
(:class:`~.catalog.DirectoryCatalog`, ``reflectvlm view DIR``)."""
