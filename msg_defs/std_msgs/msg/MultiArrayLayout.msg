# Generic multi-dimensional array layout; dimensions are ordered from outer most to inner most.
# soul_ao convention: dim[0] is the frame (size 1, stride = total elements, label "frame=<k>"),
# the following dims give the array shape.

MultiArrayDimension[] dim # Array of dimension properties
uint32 data_offset        # padding bytes at front of data
