# A key value pair that maps an integer class_id to a string class label.
uint16 class_id
string class_name
