"""The data the project builds or names itself: the synthetic BOP scenes, the LM-O real-RGB
folder, and the named data sources (:mod:`geo6dpose.datagen.sources`) every tool reads them from."""
