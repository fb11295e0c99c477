# 1-nearest neighbour: the classifier of the correctness proof (Lemma 2).
name: knn
