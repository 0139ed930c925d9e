# Defines a classification result: a set of class probabilities without pose.
std_msgs/Header header

# A list of class probabilities. This list need not provide a probability for every possible class.
ObjectHypothesis[] results
