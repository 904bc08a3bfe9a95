# no callbacks
