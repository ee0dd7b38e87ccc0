"""Bounds that several sections' keys share."""

# Every temperature of a build (the plate, the chamber, the ILT and its reference: the
# material.*_temperature_k keys, optimize.t_ref_k, --t-ref) lies in this range [K]: nothing in an
# LPBF machine is below 0 C, and 2000 K is above the liquidus of the alloys it builds (316L
# ~1700 K, IN718 ~1610 K, Ti-6Al-4V ~1930 K): the part would be molten.
BUILD_T_MIN_K, BUILD_T_MAX_K = 273.15, 2000.0
BUILD_T_WHY = "a build's temperatures lie between 0 C and 2000 K (above the melting range of LPBF alloys)"
