//! Wire protocol of the swarm mesh (being built, see issue 4).
