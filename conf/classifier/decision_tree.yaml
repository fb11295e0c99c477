# scikit-learn decision tree with default settings (paper Section 5.2).
name: decision_tree
