"""Markets: the regulation signal, the reference built from it, the performance score and
the settlement, behind one Market protocol."""
