# An object hypothesis that contains no pose information.
# The unique ID of the object class; to get more information about the class,
# use a class lookup such as LabelInfo.
string class_id

# The probability or confidence value of the detected object, by convention in [0, 1].
float64 score
